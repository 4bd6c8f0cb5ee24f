//! Figure 2, [`heatmap_sequence`]: `grid x grid` fields as heatmaps `160` pixels a side, one row
//! per [`HeatmapRow`] and one column per time step; value `r * grid + c` of a frame is drawn in
//! row `r` from the top, column `c` from the left. The rows of a [`HeatmapGroup`] share one
//! colour scale ([`HeatmapScale`]: `[-limit, limit]` or `[0, limit]`, `limit` the group's largest
//! finite absolute value, 1 when that is 0 or there is none) and its colour bar, ticked at round
//! values; non-finite values are grey. The label column and the colour bars are as wide as their
//! text.
//!
//! `HEATMAP_EDGE`, the blank band along the figure's top and bottom, is also the bottom band of
//! Figure 1 and of the line figures.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, ensure};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::draw::{Figure, diverging_colour, ensure_font, font, save, sequential_colour};

/// Side in pixels of one heatmap, its margin included.
const HEATMAP_CELL: u32 = 160;
/// Blank band above the column titles and below the last group of heatmaps.
pub(super) const HEATMAP_EDGE: u32 = 12;
/// Height of the first line of a column title.
const HEATMAP_TITLE_LINE: u32 = 24;
/// Height of each further line of a column title.
const HEATMAP_SUBTITLE_LINE: u32 = 18;
/// Vertical gap between two groups of rows.
const HEATMAP_GROUP_GAP: u32 = 24;
/// Font size of row labels and of a column title's first line.
const HEATMAP_LABEL_FONT: u32 = 18;
/// Font size of a column title's further lines.
const HEATMAP_SUBTITLE_FONT: u32 = 14;
/// Font size of colour-bar tick labels.
const HEATMAP_TICK_FONT: u32 = 13;
/// Blank room on each side of the widest row label.
const HEATMAP_LABEL_PAD: u32 = 24;
/// Width of a colour bar's colour strip.
const HEATMAP_STRIP: u32 = 18;
/// Room left of a colour strip.
const HEATMAP_BAR_BEFORE: u32 = 10;
/// Room between a colour strip and its tick labels (the tick marks included).
const HEATMAP_BAR_GAP: u32 = 10;
/// Room right of the widest tick label.
const HEATMAP_BAR_AFTER: u32 = 14;
/// Tick labels per colour bar, at most.
const HEATMAP_TICKS: usize = 7;

/// Colour of values that are not finite (a diverged rollout) in a heatmap.
const NOT_FINITE: RGBColor = RGBColor(128, 128, 128);

/// One row of Figure 2.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HeatmapRow {
    /// Label left of the row (`Ground truth`, `LILAD`, `|ICL - truth|`).
    pub label: String,
    /// One frame per column, each `grid * grid` values in row-major order: value `r * grid + c`
    /// is drawn in row `r` from the top, column `c` from the left.
    pub frames: Vec<Vec<f64>>,
}

/// How a group of heatmaps maps its values to colours.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeatmapScale {
    /// Signed values ([`diverging_colour`]): symmetric around 0, blue negative, white 0, red
    /// positive, running to the group's largest finite absolute value.
    Diverging,
    /// Magnitudes such as errors ([`sequential_colour`]): white at 0 to dark purple at the
    /// group's largest finite value.
    Sequential,
}

/// Rows of Figure 2 that share one colour scale, shown by a colour bar beside them.
#[derive(Debug, Clone, PartialEq)]
pub struct HeatmapGroup {
    /// The rows, top to bottom.
    pub rows: Vec<HeatmapRow>,
    /// How values become colours.
    pub scale: HeatmapScale,
    /// What the colour bar measures (`state`, `|error|`), written above it.
    pub bar_label: String,
}

/// Figure 2: a grid of heatmaps, one row per row of `groups`, one column per entry of `columns`
/// (its title: a first line in the title font, further lines after `\n` smaller), each a
/// `grid x grid` field. The rows of a group share one colour scale ([`HeatmapScale`]) and its
/// colour bar on the right, ticked at round values; a gap separates the groups. Non-finite
/// values are grey. The label column and the colour bars are as wide as their text, so every
/// label fits. Writes `<path_stem>.png` and `<path_stem>.svg` and returns their paths.
///
/// Errors, before anything is written, when `groups`, a group's rows, `columns` or `grid` is
/// empty or zero, when a row has not one frame per column, or when a frame has not
/// `grid * grid` values.
pub fn heatmap_sequence(
    path_stem: &Path,
    groups: &[HeatmapGroup],
    columns: &[String],
    grid: usize,
) -> Result<Vec<PathBuf>> {
    validate_heatmaps(groups, columns, grid)?;
    ensure_font()?;
    let layout = HeatmapLayout::of(groups, columns)?;
    let limits = groups.iter().map(group_limit).collect();
    save(
        path_stem,
        &HeatmapFigure {
            groups,
            columns,
            grid,
            limits,
            layout,
        },
    )
}

/// The checks of [`heatmap_sequence`].
fn validate_heatmaps(groups: &[HeatmapGroup], columns: &[String], grid: usize) -> Result<()> {
    ensure!(!groups.is_empty(), "heatmap sequence: no rows to draw");
    ensure!(!columns.is_empty(), "heatmap sequence: no columns to draw");
    ensure!(
        grid > 0,
        "heatmap sequence: the grid size must be at least 1"
    );
    let cells = grid
        .checked_mul(grid)
        .context("heatmap sequence: grid too large")?;
    for (g, group) in groups.iter().enumerate() {
        ensure!(
            !group.rows.is_empty(),
            "heatmap sequence: group {} has no rows",
            g + 1
        );
        for row in &group.rows {
            ensure!(
                row.frames.len() == columns.len(),
                "heatmap sequence: row `{}` has {} frames for {} columns",
                row.label,
                row.frames.len(),
                columns.len()
            );
            for (frame, title) in row.frames.iter().zip(columns) {
                ensure!(
                    frame.len() == cells,
                    "heatmap sequence: row `{}`, column `{}` has {} values, expected {grid} x {grid} = {cells}",
                    row.label,
                    title.replace('\n', " "),
                    frame.len()
                );
            }
        }
    }
    Ok(())
}

/// The end of a group's colour scale: its largest finite absolute value (1 when there is
/// none, or it is 0).
fn group_limit(group: &HeatmapGroup) -> f64 {
    let limit = group
        .rows
        .iter()
        .flat_map(|row| row.frames.iter().flatten())
        .filter(|v| v.is_finite())
        .fold(0.0_f64, |m, v| m.max(v.abs()));
    if limit > 0.0 { limit } else { 1.0 }
}

/// Where the parts of Figure 2 go, in pixels from the top-left corner.
#[derive(Debug, Clone, PartialEq)]
struct HeatmapLayout {
    /// Width of the row-label column.
    label_width: u32,
    /// Top of the first row of heatmaps (below the column titles).
    body_top: u32,
    /// Top of each group's first row.
    group_tops: Vec<u32>,
    /// Left edge of the colour bars' column, and its width.
    bar_left: u32,
    bar_width: u32,
    /// Width and height of the figure.
    size: (u32, u32),
}

impl HeatmapLayout {
    /// The layout of `groups` under `columns`, sized so that the widest row label and tick
    /// label fit.
    fn of(groups: &[HeatmapGroup], columns: &[String]) -> Result<Self> {
        let text_width = |text: &str, size: u32| -> Result<u32> {
            Ok(font(size)
                .font
                .box_size(text)
                .map_err(|err| anyhow::anyhow!("measuring `{text}`: {err:?}"))?
                .0)
        };
        let mut label_width = 0;
        for row in groups.iter().flat_map(|g| &g.rows) {
            label_width = label_width.max(text_width(&row.label, HEATMAP_LABEL_FONT)?);
        }
        let label_width = label_width + 2 * HEATMAP_LABEL_PAD;
        let mut tick_width = 0;
        for group in groups {
            for (_, label) in colour_bar_ticks(group.scale, group_limit(group)) {
                tick_width = tick_width.max(text_width(&label, HEATMAP_TICK_FONT)?);
            }
        }
        let mut bar_label_width = 0;
        for group in groups {
            bar_label_width = bar_label_width.max(text_width(&group.bar_label, HEATMAP_TICK_FONT)?);
        }
        let bar_width = (HEATMAP_BAR_BEFORE + HEATMAP_STRIP + HEATMAP_BAR_GAP + tick_width)
            .max(HEATMAP_BAR_BEFORE + bar_label_width)
            + HEATMAP_BAR_AFTER;
        let title_lines = columns
            .iter()
            .map(|t| t.lines().count().max(1))
            .max()
            .unwrap_or(1);
        let body_top =
            HEATMAP_EDGE + HEATMAP_TITLE_LINE + HEATMAP_SUBTITLE_LINE * (title_lines as u32 - 1);
        let mut group_tops = Vec::with_capacity(groups.len());
        let mut top = body_top;
        for group in groups {
            group_tops.push(top);
            let rows =
                u32::try_from(group.rows.len()).context("heatmap sequence: too many rows")?;
            top = rows
                .checked_mul(HEATMAP_CELL)
                .and_then(|h| h.checked_add(top + HEATMAP_GROUP_GAP))
                .context("heatmap sequence: too many rows")?;
        }
        let height = top - HEATMAP_GROUP_GAP + HEATMAP_EDGE;
        let cols = u32::try_from(columns.len()).context("heatmap sequence: too many columns")?;
        let bar_left = cols
            .checked_mul(HEATMAP_CELL)
            .and_then(|w| w.checked_add(label_width))
            .context("heatmap sequence: too many columns")?;
        Ok(Self {
            label_width,
            body_top,
            group_tops,
            bar_left,
            bar_width,
            size: (bar_left + bar_width, height),
        })
    }

    /// Top-left corner of the heatmap in row `row` of group `group`, column `col`.
    fn cell(&self, group: usize, row: usize, col: usize) -> (u32, u32) {
        (
            self.label_width + col as u32 * HEATMAP_CELL,
            self.group_tops[group] + row as u32 * HEATMAP_CELL,
        )
    }
}

/// The colour bar's ticks: round values (multiples of 1, 2 or 5 times a power of ten) over
/// the scale, with their labels.
fn colour_bar_ticks(scale: HeatmapScale, limit: f64) -> Vec<(f64, String)> {
    let (lo, hi) = scale_range(scale, limit);
    nice_ticks(lo, hi, HEATMAP_TICKS)
}

/// The values a scale runs over: `[-limit, limit]` or `[0, limit]`.
fn scale_range(scale: HeatmapScale, limit: f64) -> (f64, f64) {
    match scale {
        HeatmapScale::Diverging => (-limit, limit),
        HeatmapScale::Sequential => (0.0, limit),
    }
}

/// The colour of `value` on a scale ending at `limit`.
fn scale_colour(scale: HeatmapScale, value: f64, limit: f64) -> RGBColor {
    if !value.is_finite() {
        return NOT_FINITE;
    }
    match scale {
        HeatmapScale::Diverging => diverging_colour(value / limit),
        HeatmapScale::Sequential => sequential_colour(value / limit),
    }
}

/// At most `max_ticks` round values in `[lo, hi]` (multiples of 1, 2, 2.5 or 5 times a power
/// of ten, as many as fit), labelled with as many decimals as the step needs: fixed point for
/// steps from `1e-3` to `1e4`, otherwise scientific.
fn nice_ticks(lo: f64, hi: f64, max_ticks: usize) -> Vec<(f64, String)> {
    let span = hi - lo;
    if !(span.is_finite() && span > 0.0) {
        return vec![(lo, format!("{lo}"))];
    }
    let count = |step: f64| ((hi / step + 1e-9).floor() - (lo / step - 1e-9).ceil()) as usize + 1;
    let magnitude = 10f64.powf((span / max_ticks.max(1) as f64).log10().floor());
    let (mantissa, step) = [1.0, 2.0, 2.5, 5.0, 10.0, 20.0]
        .into_iter()
        .map(|m| (m, m * magnitude))
        .find(|&(_, step)| count(step) <= max_ticks.max(2))
        .unwrap_or((20.0, 20.0 * magnitude));
    let exponent = step.log10().floor() as i32;
    let decimals = (-exponent).max(0) as usize + usize::from(mantissa == 2.5);
    let label = |v: f64| {
        if v.abs() < step * 1e-6 {
            "0".to_string()
        } else if (-3..4).contains(&exponent) {
            format!("{v:.decimals$}")
        } else {
            format!("{v:.1e}")
        }
    };
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last)
        .map(|k| {
            let v = k as f64 * step;
            (v, label(v))
        })
        .collect()
}

struct HeatmapFigure<'a> {
    groups: &'a [HeatmapGroup],
    columns: &'a [String],
    grid: usize,
    /// The end of each group's colour scale.
    limits: Vec<f64>,
    layout: HeatmapLayout,
}

impl Figure for HeatmapFigure<'_> {
    fn size(&self) -> (u32, u32) {
        self.layout.size
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let layout = &self.layout;
        for (col, title) in self.columns.iter().enumerate() {
            let x = (layout.label_width + col as u32 * HEATMAP_CELL + HEATMAP_CELL / 2) as i32;
            self.draw_title(root, title, x)?;
        }
        for (g, group) in self.groups.iter().enumerate() {
            for (r, row) in group.rows.iter().enumerate() {
                let (_, top) = layout.cell(g, r, 0);
                let centre = (
                    (layout.label_width / 2) as i32,
                    (top + HEATMAP_CELL / 2) as i32,
                );
                let style = font(HEATMAP_LABEL_FONT).pos(Pos::new(HPos::Center, VPos::Center));
                root.draw(&Text::new(row.label.clone(), centre, style))?;
                for (c, frame) in row.frames.iter().enumerate() {
                    let (left, top) = layout.cell(g, r, c);
                    let area = root
                        .clone()
                        .shrink((left, top), (HEATMAP_CELL, HEATMAP_CELL));
                    self.draw_frame(&area, frame, group.scale, self.limits[g])?;
                }
            }
            self.draw_colour_bar(root, g)?;
        }
        Ok(())
    }
}

impl HeatmapFigure<'_> {
    /// A column title centred on `x`: its first line in the label font, the others smaller.
    fn draw_title<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        title: &str,
        x: i32,
    ) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let mut top = HEATMAP_EDGE;
        for (k, line) in title.lines().enumerate() {
            let (size, height, colour) = if k == 0 {
                (HEATMAP_LABEL_FONT, HEATMAP_TITLE_LINE, BLACK)
            } else {
                (
                    HEATMAP_SUBTITLE_FONT,
                    HEATMAP_SUBTITLE_LINE,
                    RGBColor(80, 80, 80),
                )
            };
            let style = font(size)
                .color(&colour)
                .pos(Pos::new(HPos::Center, VPos::Center));
            let y = (top + height / 2) as i32;
            root.draw(&Text::new(line.to_string(), (x, y), style))?;
            top += height;
        }
        Ok(())
    }

    /// One heatmap, inset by a small margin and framed.
    fn draw_frame<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        frame: &[f64],
        scale: HeatmapScale,
        limit: f64,
    ) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let (w, h) = area.dim_in_pixel();
        let inset = 6_i32;
        let side = (w.min(h) as i32 - 2 * inset).max(self.grid as i32);
        let g = self.grid as i32;
        let edge = |k: i32| inset + k * side / g;
        for (index, &value) in frame.iter().enumerate() {
            let (r, c) = ((index / self.grid) as i32, (index % self.grid) as i32);
            area.draw(&Rectangle::new(
                [(edge(c), edge(r)), (edge(c + 1), edge(r + 1))],
                scale_colour(scale, value, limit).filled(),
            ))?;
        }
        area.draw(&Rectangle::new(
            [(inset, inset), (inset + side, inset + side)],
            BLACK.stroke_width(1),
        ))?;
        Ok(())
    }

    /// The colour bar of group `g`, beside its rows: the colour strip over the group's range
    /// with tick marks and labels on its right.
    fn draw_colour_bar<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        g: usize,
    ) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let group = &self.groups[g];
        let limit = self.limits[g];
        let (lo, hi) = scale_range(group.scale, limit);
        let rows = group.rows.len() as u32;
        // The strip spans the heatmaps of the group, without their insets.
        let top = (self.layout.group_tops[g] + 6) as i32;
        let bottom = (self.layout.group_tops[g] + rows * HEATMAP_CELL - 6) as i32;
        let left = (self.layout.bar_left + HEATMAP_BAR_BEFORE) as i32;
        let right = left + HEATMAP_STRIP as i32;
        let y_of =
            |v: f64| bottom - ((v - lo) / (hi - lo) * f64::from(bottom - top)).round() as i32;
        const SLICES: i32 = 128;
        for k in 0..SLICES {
            let y0 = bottom - (bottom - top) * k / SLICES;
            let y1 = bottom - (bottom - top) * (k + 1) / SLICES;
            let value = lo + (hi - lo) * (f64::from(k) + 0.5) / f64::from(SLICES);
            let colour = scale_colour(group.scale, value, limit);
            root.draw(&Rectangle::new([(left, y1), (right, y0)], colour.filled()))?;
        }
        root.draw(&Rectangle::new(
            [(left, top), (right, bottom)],
            BLACK.stroke_width(1),
        ))?;
        // The bar's title sits in the band above it: the column titles' band over the first
        // group, the gap between groups (wider than the font) over the others.
        let title = font(HEATMAP_TICK_FONT).pos(Pos::new(HPos::Left, VPos::Bottom));
        root.draw(&Text::new(group.bar_label.clone(), (left, top - 4), title))?;
        let style = font(HEATMAP_TICK_FONT).pos(Pos::new(HPos::Left, VPos::Center));
        for (value, label) in colour_bar_ticks(group.scale, limit) {
            let y = y_of(value);
            root.draw(&PathElement::new(
                vec![(right, y), (right + 5, y)],
                BLACK.stroke_width(1),
            ))?;
            let x = right + HEATMAP_BAR_GAP as i32;
            root.draw(&Text::new(label, (x, y), style.clone()))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::fs;

    use super::*;
    use crate::figures::draw::test_support::{is_dark, listing, png_header_size};

    /// Ground truth, LILAD and ICL (which diverges: its last frame sets the field scale and
    /// has a NaN) over two columns, and their errors in a group of their own.
    fn heatmap_groups(grid: usize) -> Vec<HeatmapGroup> {
        let frame = |scale: f64| -> Vec<f64> {
            let n = grid * grid;
            let mid = (n as f64 - 1.0) / 2.0;
            (0..n).map(|i| scale * (i as f64 - mid) / mid).collect()
        };
        let mut icl_last = frame(2.0);
        icl_last[5] = f64::NAN;
        let row = |label: &str, frames: Vec<Vec<f64>>| HeatmapRow {
            label: label.into(),
            frames,
        };
        let errors = |scale: f64| (0..grid * grid).map(|i| scale * i as f64).collect();
        vec![
            HeatmapGroup {
                rows: vec![
                    row("Ground truth", vec![frame(1.0), frame(0.5)]),
                    row("LILAD", vec![frame(1.0), frame(0.4)]),
                    row("ICL", vec![frame(1.0), icl_last]),
                ],
                scale: HeatmapScale::Diverging,
                bar_label: "state".into(),
            },
            HeatmapGroup {
                rows: vec![
                    row("|LILAD - truth|", vec![errors(0.0), errors(0.01)]),
                    row("|ICL - truth|", vec![errors(0.0), errors(0.02)]),
                ],
                scale: HeatmapScale::Sequential,
                bar_label: "|error|".into(),
            },
        ]
    }

    #[test]
    fn heatmaps_write_png_and_svg_on_a_scale_per_group() {
        let dir = tempfile::tempdir().unwrap();
        let stem = dir.path().join("figure2");
        let grid = 4;
        let groups = heatmap_groups(grid);
        let columns = ["step 0\nt = 0".to_string(), "step 20\nt = 1.00".to_string()];
        let files = heatmap_sequence(&stem, &groups, &columns, grid).unwrap();
        assert_eq!(listing(dir.path()), ["figure2.png", "figure2.svg"]);
        let layout = HeatmapLayout::of(&groups, &columns).unwrap();
        let bytes = fs::read(&files[0]).unwrap();
        assert_eq!(png_header_size(&bytes), layout.size);
        let image = image::load_from_memory(&bytes).unwrap().to_rgb8();
        assert_eq!(image.dimensions(), layout.size);

        // Pixel at the centre of value (r, c) of the heatmap in row `row` of group `group`,
        // column `col`.
        let side = HEATMAP_CELL - 12;
        let pixel = |group: usize, row: usize, col: usize, r: u32, c: u32| {
            let (left, top) = layout.cell(group, row, col);
            let x = left + 6 + (2 * c + 1) * side / 8;
            let y = top + 6 + (2 * r + 1) * side / 8;
            image.get_pixel(x, y).0
        };
        let rgb = |c: RGBColor| [c.0, c.1, c.2];
        // Last value of the ICL frame in column 2 is the field scale's top: darkest red,
        // bottom right.
        assert_eq!(pixel(0, 2, 1, 3, 3), rgb(diverging_colour(1.0)));
        // First value is its bottom, in the top-left corner.
        assert_eq!(pixel(0, 2, 1, 0, 0), rgb(diverging_colour(-1.0)));
        // The NaN (index 5: row 1, column 1) is grey.
        assert_eq!(pixel(0, 2, 1, 1, 1), rgb(NOT_FINITE));
        // Ground truth in column 1 is on the same scale, so half as strong.
        assert_eq!(pixel(0, 0, 0, 3, 3), rgb(diverging_colour(0.5)));
        // The errors have their own scale: ICL's largest error is its top, LILAD's half.
        assert_eq!(pixel(1, 1, 1, 3, 3), rgb(sequential_colour(1.0)));
        assert_eq!(pixel(1, 0, 1, 3, 3), rgb(sequential_colour(0.5)));
        assert_eq!(pixel(1, 0, 0, 3, 3), rgb(sequential_colour(0.0)));

        // Titles are rendered above the first column.
        let dark_in = |xs: std::ops::Range<u32>, ys: std::ops::Range<u32>| {
            xs.flat_map(|x| ys.clone().map(move |y| (x, y)))
                .filter(|&(x, y)| is_dark(image.get_pixel(x, y)))
                .count()
        };
        let titles = dark_in(
            layout.label_width..layout.label_width + HEATMAP_CELL,
            0..layout.body_top,
        );
        assert!(titles > 20, "title not drawn ({titles} dark pixels)");
        // Every label fits: nothing is drawn on the figure's outer band, and the row labels
        // stay clear of the heatmaps.
        let (width, height) = layout.size;
        assert_eq!(dark_in(width - 4..width, 0..height), 0, "right edge");
        assert_eq!(dark_in(0..4, 0..height), 0, "left edge");
        assert_eq!(
            dark_in(layout.label_width - 8..layout.label_width + 4, 0..height),
            0,
            "row labels reach the heatmaps"
        );
        // The colour bars' labels are drawn (ticks of both groups).
        let bars = dark_in(
            layout.bar_left + HEATMAP_BAR_BEFORE + HEATMAP_STRIP + 6..width,
            0..height,
        );
        assert!(bars > 100, "tick labels not drawn ({bars} dark pixels)");

        let text = fs::read_to_string(&files[1]).unwrap();
        for needle in [
            "step 0",
            "t = 1.00",
            "Ground truth",
            "LILAD",
            "ICL",
            "|ICL - truth|",
            "|error|",
            "0.15",
            "0.30",
        ] {
            assert!(text.contains(needle), "SVG lacks {needle}");
        }
    }

    #[test]
    fn colour_bar_ticks_are_round_values_with_enough_decimals() {
        let labels = |ticks: Vec<(f64, String)>| -> Vec<String> {
            ticks.into_iter().map(|(_, label)| label).collect()
        };
        assert_eq!(
            labels(colour_bar_ticks(HeatmapScale::Diverging, 0.98)),
            ["-0.75", "-0.50", "-0.25", "0", "0.25", "0.50", "0.75"]
        );
        assert_eq!(
            labels(colour_bar_ticks(HeatmapScale::Diverging, 1.0)),
            ["-1.0", "-0.5", "0", "0.5", "1.0"]
        );
        assert_eq!(
            labels(colour_bar_ticks(HeatmapScale::Sequential, 0.26)),
            ["0", "0.05", "0.10", "0.15", "0.20", "0.25"]
        );
        assert_eq!(
            labels(colour_bar_ticks(HeatmapScale::Sequential, 3.0e-5)),
            [
                "0", "5.0e-6", "1.0e-5", "1.5e-5", "2.0e-5", "2.5e-5", "3.0e-5"
            ]
        );
        assert_eq!(
            labels(colour_bar_ticks(HeatmapScale::Sequential, 1234.0)),
            ["0", "200", "400", "600", "800", "1000", "1200"]
        );
        for (value, _) in colour_bar_ticks(HeatmapScale::Diverging, 0.98) {
            assert!(value.abs() <= 0.98);
        }
    }
}
