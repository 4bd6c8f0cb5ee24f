//! The paper's figures, drawn from plain data so they do not depend on how the models are built.
//!
//! - [`phase_portraits`]: Figure 1, phase portraits of a two-dimensional system side by side
//!   (for the pendulum: ICL, LILAD, ground truth), each with its vector field and rollouts, all
//!   in one bounding box, then the methods' errors over time; a legend and a caption below.
//! - [`heatmap_sequence`]: Figure 2, snapshots of a field on a square grid (the reaction-diffusion
//!   surrogate), one row per method and one column per time step, in groups of rows that share
//!   a colour scale (the fields on one, their errors on another).
//!
//! Every figure is written twice, as `<stem>.png` and `<stem>.svg`. Each file is first written
//! to a hidden temporary file in the same directory and then renamed over the target, so a
//! reader never sees half a figure and a failed drawing leaves no file behind.
//!
//! Text is drawn with a subset of DejaVu Sans embedded in the binary (`assets/` of this crate, with
//! its licence), so the PNGs have their titles and labels on a machine without any fonts installed.
//! The SVGs name the `sans-serif` family and leave the glyphs to the viewer.

pub mod run;

use std::ffi::OsString;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result, ensure};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{FontStyle, register_font};

/// The embedded font: DejaVu Sans cut down to printable ASCII, Greek and a few symbols.
static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans-subset.ttf");

/// The family every text element asks for.
const FONT_FAMILY: &str = "sans-serif";

/// Width and height in pixels of one phase-portrait panel.
const PANEL_SIZE: (u32, u32) = (480, 500);

/// Side in pixels of one heatmap, its margin included.
const HEATMAP_CELL: u32 = 160;
/// Blank band above the column titles and below the last group of heatmaps.
const HEATMAP_EDGE: u32 = 12;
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

/// Rollout colours, by rollout index: the same initial state gets the same colour in every panel.
const ROLLOUT_COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// A rectangle of the plane: `x = (min, max)`, `y = (min, max)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    /// Horizontal range.
    pub x: (f64, f64),
    /// Vertical range.
    pub y: (f64, f64),
}

impl Bounds {
    /// The smallest box holding every finite point, widened on each side by `margin` times its
    /// width (horizontally) or height (vertically). A side of zero length (all points on one
    /// line) is first given the length `max(|centre|, 1)`. Points with a non-finite coordinate
    /// are skipped; an error if none is left.
    pub fn around(points: impl IntoIterator<Item = [f64; 2]>, margin: f64) -> Result<Bounds> {
        ensure!(
            margin.is_finite() && margin >= 0.0,
            "bounding box margin must be a finite number >= 0, got {margin}"
        );
        let mut x = (f64::INFINITY, f64::NEG_INFINITY);
        let mut y = (f64::INFINITY, f64::NEG_INFINITY);
        for [px, py] in points {
            if px.is_finite() && py.is_finite() {
                x = (x.0.min(px), x.1.max(px));
                y = (y.0.min(py), y.1.max(py));
            }
        }
        ensure!(x.0 <= x.1, "no finite point to compute a bounding box from");
        let widen = |(lo, hi): (f64, f64)| {
            let centre = 0.5 * (lo + hi);
            let span = if hi > lo {
                hi - lo
            } else {
                centre.abs().max(1.0)
            };
            let half = 0.5 * span + margin * span;
            (centre - half, centre + half)
        };
        Ok(Bounds {
            x: widen(x),
            y: widen(y),
        })
    }

    /// Whether `p` lies in the box (edges included).
    pub fn contains(&self, p: [f64; 2]) -> bool {
        (self.x.0..=self.x.1).contains(&p[0]) && (self.y.0..=self.y.1).contains(&p[1])
    }

    fn width(&self) -> f64 {
        self.x.1 - self.x.0
    }

    fn height(&self) -> f64 {
        self.y.1 - self.y.0
    }

    fn validate(&self) -> Result<()> {
        for (name, (lo, hi)) in [("x", self.x), ("y", self.y)] {
            ensure!(
                lo.is_finite() && hi.is_finite() && lo < hi,
                "bounding box: the {name} range ({lo}, {hi}) must be finite with min < max"
            );
        }
        Ok(())
    }
}

/// One panel of a phase portrait.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PhasePanel {
    /// Title above the panel (`ICL`, `LILAD`, `Ground truth`).
    pub title: String,
    /// Arrows `[x, y, dx, dy]`: from the point `(x, y)` along `(dx, dy)`, usually from
    /// [`vector_field_grid`]. Drawn normalised, see [`phase_portraits`].
    pub field: Vec<[f64; 4]>,
    /// Rollouts as sequences of states `[x, y]`, each drawn as a line with a dot at its start.
    pub rollouts: Vec<Vec<[f64; 2]>>,
}

/// What Figure 1 shows besides its portraits: a legend, a caption, and the error of each
/// method's rollouts over time in a panel of its own.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PhaseAnnotations {
    /// One legend entry per rollout index, beside a dot of its colour (its initial state).
    pub rollout_labels: Vec<String>,
    /// The legend entry of the grey arrows (what the vector field shows).
    pub field_label: String,
    /// The panel right of the portraits; none when `None`.
    pub errors: Option<ErrorPanel>,
    /// Lines of text under the legend.
    pub caption: Vec<String>,
}

/// The error panel of Figure 1: one line per series over the steps, on a logarithmic axis.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ErrorPanel {
    /// Title above the panel.
    pub title: String,
    /// Label of the vertical axis.
    pub y_label: String,
    /// Each series' name and its error at steps `0, 1, ..`; a value that is not finite and
    /// positive leaves a gap.
    pub series: Vec<(String, Vec<f64>)>,
}

/// Colours of Figure 1's error series, by series index: neutral, so that they do not read as
/// the rollouts' colours.
const SERIES_COLOURS: [RGBColor; 4] = [
    RGBColor(0, 0, 0),
    RGBColor(140, 140, 140),
    RGBColor(190, 120, 0),
    RGBColor(0, 120, 110),
];

/// Height of Figure 1's legend band and of each of its caption lines.
const PHASE_BAND: u32 = 30;

/// The common bounding box of every rollout of every panel, widened by `margin` (a fraction of
/// each side, e.g. `0.1`); see [`Bounds::around`]. Pass only the ground-truth panel to get the
/// paper's box, which a diverging rollout leaves (it is then cut at the edge of the box).
pub fn common_bounds(panels: &[PhasePanel], margin: f64) -> Result<Bounds> {
    Bounds::around(
        panels
            .iter()
            .flat_map(|panel| panel.rollouts.iter().flatten().copied()),
        margin,
    )
}

/// Arrows `[x, y, dx, dy]` of the one-step map `step` on an `n x n` grid over `bounds`:
/// `(dx, dy) = step(x) - x` at the centres of the `n x n` cells that split the box, rows from
/// the bottom (`y` smallest) up and, within a row, `x` increasing. Empty for `n = 0`.
pub fn vector_field_grid(
    bounds: Bounds,
    n: usize,
    step: impl Fn([f64; 2]) -> [f64; 2],
) -> Vec<[f64; 4]> {
    let centre = |(lo, hi): (f64, f64), i: usize| lo + (i as f64 + 0.5) * (hi - lo) / n as f64;
    let mut arrows = Vec::with_capacity(n * n);
    for j in 0..n {
        for i in 0..n {
            let x = [centre(bounds.x, i), centre(bounds.y, j)];
            let next = step(x);
            arrows.push([x[0], x[1], next[0] - x[0], next[1] - x[1]]);
        }
    }
    arrows
}

/// Figure 1: the panels side by side, each `480 x 500` pixels, in the same box `bounds`, with the
/// axes named by `labels` (`[horizontal, vertical]`, e.g. `["theta", "theta_dot"]`). Writes
/// `<path_stem>.png` and `<path_stem>.svg` and returns their paths.
///
/// Arrows are normalised for readability. Each is first measured in units of the box (its `dx`
/// divided by the box width, `dy` by the box height), so both axes count alike whatever their
/// ranges. It keeps its direction, and its length is `0.9 * spacing * sqrt(m / m_max)`, where
/// `spacing` is the grid spacing (the box side over the square root of the number of arrows),
/// `m` the arrow's magnitude and `m_max` the largest in that panel. The largest arrow then
/// nearly reaches the next grid point, and the square root keeps slow arrows near an equilibrium
/// visible. Arrows with a non-finite entry or of zero length are left out.
///
/// Rollouts are lines coloured by their index (the same initial state has the same colour in
/// every panel) with a dot at the first state; parts outside the box are cut at its edge.
///
/// `annotations` adds, right of the portraits, the error panel (one neutral colour per series,
/// the legend inside it), and below them a legend band (each rollout's colour and label, the
/// arrows' meaning) and the caption's lines.
///
/// Errors, before anything is written, on an empty panel list or an invalid box.
pub fn phase_portraits(
    path_stem: &Path,
    panels: &[PhasePanel],
    bounds: Bounds,
    labels: [&str; 2],
    annotations: &PhaseAnnotations,
) -> Result<Vec<PathBuf>> {
    ensure!(!panels.is_empty(), "phase portraits: no panels to draw");
    bounds.validate().context("phase portraits")?;
    let columns = panels.len() + usize::from(annotations.errors.is_some());
    let width = u32::try_from(columns)
        .ok()
        .and_then(|n| n.checked_mul(PANEL_SIZE.0))
        .context("phase portraits: too many panels")?;
    let bands = 1 + u32::try_from(annotations.caption.len()).unwrap_or(u32::MAX);
    let height = bands
        .checked_mul(PHASE_BAND)
        .and_then(|h| h.checked_add(PANEL_SIZE.1 + HEATMAP_EDGE))
        .context("phase portraits: too many caption lines")?;
    save(
        path_stem,
        &PhaseFigure {
            panels,
            bounds,
            labels,
            annotations,
            size: (width, height),
        },
    )
}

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

/// The sequential colour map: `s` in `[0, 1]` (clamped) from white to dark purple
/// (ColorBrewer Purples).
pub fn sequential_colour(s: f64) -> RGBColor {
    const STOPS: [(u8, u8, u8); 9] = [
        (252, 251, 253),
        (239, 237, 245),
        (218, 218, 235),
        (188, 189, 220),
        (158, 154, 200),
        (128, 125, 186),
        (106, 81, 163),
        (84, 39, 143),
        (63, 0, 125),
    ];
    let s = if s.is_nan() { 0.0 } else { s.clamp(0.0, 1.0) };
    interpolate(&STOPS, s)
}

/// The diverging colour map: `s` in `[-1, 1]` (clamped) from dark blue through white to dark
/// red (ColorBrewer RdBu, reversed).
pub fn diverging_colour(s: f64) -> RGBColor {
    const STOPS: [(u8, u8, u8); 11] = [
        (5, 48, 97),
        (33, 102, 172),
        (67, 147, 195),
        (146, 197, 222),
        (209, 229, 240),
        (247, 247, 247),
        (253, 219, 199),
        (244, 165, 130),
        (214, 96, 77),
        (178, 24, 43),
        (103, 0, 31),
    ];
    let s = if s.is_nan() { 0.0 } else { s.clamp(-1.0, 1.0) };
    interpolate(&STOPS, (s + 1.0) * 0.5)
}

/// The colour at `s` in `[0, 1]` along evenly spaced `stops`, linearly between neighbours.
fn interpolate(stops: &[(u8, u8, u8)], s: f64) -> RGBColor {
    let pos = s * (stops.len() - 1) as f64;
    let i = (pos.floor() as usize).min(stops.len() - 2);
    let f = pos - i as f64;
    let mix = |a: u8, b: u8| (f64::from(a) + f * (f64::from(b) - f64::from(a))).round() as u8;
    let (a, b) = (stops[i], stops[i + 1]);
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// A figure that can be drawn on any plotters backend.
trait Figure {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static;
}

/// Registers the embedded font once, under the families plotters may ask for.
fn ensure_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        ["sans-serif", "serif", "monospace"]
            .iter()
            .all(|family| register_font(family, FontStyle::Normal, FONT).is_ok())
    });
    ensure!(ok, "the embedded figure font could not be loaded");
    Ok(())
}

/// `<stem>.<extension>`, keeping any dot already in the stem (`fig.1` gives `fig.1.png`).
fn with_extension(stem: &Path, extension: &str) -> PathBuf {
    let mut name = OsString::from(stem.as_os_str());
    name.push(".");
    name.push(extension);
    PathBuf::from(name)
}

/// Draws `figure` to `<stem>.png` and `<stem>.svg`, each atomically.
fn save(stem: &Path, figure: &impl Figure) -> Result<Vec<PathBuf>> {
    ensure_font()?;
    let png = with_extension(stem, "png");
    let svg = with_extension(stem, "svg");
    if let Some(dir) = png.parent().filter(|d| !d.as_os_str().is_empty()) {
        fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let size = figure.size();

    // The temporary path is declared first so that it is dropped last: the bitmap backend
    // saves on drop when drawing failed half-way, and dropping the path then removes what it
    // saved.
    let tmp = lilad_dataset::atomic::temporary_beside(&png)
        .with_context(|| format!("cannot write {}", png.display()))?
        .into_temp_path();
    {
        let root = BitMapBackend::new(&tmp, size).into_drawing_area();
        root.fill(&WHITE)?;
        figure.draw(&root)?;
        root.present()
            .with_context(|| format!("cannot write {}", png.display()))?;
    }
    lilad_dataset::atomic::persist_path(tmp, &png)
        .with_context(|| format!("cannot write {}", png.display()))?;

    let mut text = String::new();
    {
        let root = SVGBackend::with_string(&mut text, size).into_drawing_area();
        root.fill(&WHITE)?;
        figure.draw(&root)?;
        root.present()?;
    }
    lilad_dataset::atomic::write_atomic(&svg, text.as_bytes())
        .with_context(|| format!("cannot write {}", svg.display()))?;

    Ok(vec![png, svg])
}

/// Text style in the embedded font.
fn font(size: u32) -> TextStyle<'static> {
    (FONT_FAMILY, size).into_font().color(&BLACK)
}

struct PhaseFigure<'a> {
    panels: &'a [PhasePanel],
    bounds: Bounds,
    labels: [&'a str; 2],
    annotations: &'a PhaseAnnotations,
    size: (u32, u32),
}

impl Figure for PhaseFigure<'_> {
    fn size(&self) -> (u32, u32) {
        self.size
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let (top, bottom) = root.split_vertically(PANEL_SIZE.1);
        let columns = self.panels.len() + usize::from(self.annotations.errors.is_some());
        let areas = top.split_evenly((1, columns));
        for (area, panel) in areas.iter().zip(self.panels) {
            self.draw_portrait(area, panel)?;
        }
        if let (Some(errors), Some(area)) = (&self.annotations.errors, areas.last()) {
            draw_error_panel(area, errors)?;
        }
        self.draw_legend(&bottom)?;
        for (i, line) in self.annotations.caption.iter().enumerate() {
            let y = ((i as u32 + 1) * PHASE_BAND + PHASE_BAND / 2) as i32;
            bottom.draw(&Text::new(
                line.clone(),
                (16, y),
                font(15).pos(Pos::new(HPos::Left, VPos::Center)),
            ))?;
        }
        Ok(())
    }
}

impl PhaseFigure<'_> {
    /// One portrait: the arrows of its field, then its rollouts.
    fn draw_portrait<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        panel: &PhasePanel,
    ) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let b = self.bounds;
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, font(22))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(b.x.0..b.x.1, b.y.0..b.y.1)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(self.labels[0])
            .y_desc(self.labels[1])
            .label_style(font(13))
            .axis_desc_style(font(16))
            .draw()?;

        let arrows: Vec<Vec<(f64, f64)>> = arrow_paths(&panel.field, b)
            .iter()
            .flat_map(|path| clip_polyline(path, b))
            .collect();
        chart.draw_series(
            arrows
                .into_iter()
                .map(|path| PathElement::new(path, ARROW_COLOUR.stroke_width(1))),
        )?;

        for (k, rollout) in panel.rollouts.iter().enumerate() {
            let colour = ROLLOUT_COLOURS[k % ROLLOUT_COLOURS.len()];
            for piece in clip_polyline(rollout, b) {
                chart.draw_series(LineSeries::new(piece, colour.stroke_width(2)))?;
            }
            if let Some(&start) = rollout.first().filter(|&&p| b.contains(p)) {
                chart.draw_series(std::iter::once(Circle::new(
                    (start[0], start[1]),
                    5,
                    colour.filled(),
                )))?;
            }
        }
        Ok(())
    }

    /// The legend band: a dot and a label per rollout colour, then a grey arrow and the field's
    /// label, left to right at the widths of their text.
    fn draw_legend<DB: DrawingBackend>(&self, band: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let y = (PHASE_BAND / 2) as i32;
        let style = font(15).pos(Pos::new(HPos::Left, VPos::Center));
        let width = |text: &str| -> Result<i32> {
            let (w, _) = font(15)
                .font
                .box_size(text)
                .map_err(|err| anyhow::anyhow!("measuring `{text}`: {err:?}"))?;
            Ok(w as i32)
        };
        let mut x = 24;
        for (k, label) in self.annotations.rollout_labels.iter().enumerate() {
            let colour = ROLLOUT_COLOURS[k % ROLLOUT_COLOURS.len()];
            band.draw(&Circle::new((x, y), 5, colour.filled()))?;
            band.draw(&Text::new(label.clone(), (x + 12, y), style.clone()))?;
            x += 12 + width(label)? + 32;
        }
        if !self.annotations.field_label.is_empty() {
            let arrow = ARROW_COLOUR.stroke_width(2);
            band.draw(&PathElement::new(vec![(x - 6, y), (x + 22, y)], arrow))?;
            band.draw(&PathElement::new(
                vec![(x + 15, y - 5), (x + 22, y), (x + 15, y + 5)],
                arrow,
            ))?;
            band.draw(&Text::new(
                self.annotations.field_label.clone(),
                (x + 30, y),
                style,
            ))?;
        }
        Ok(())
    }
}

/// Colour of a vector field's arrows.
const ARROW_COLOUR: RGBColor = RGBColor(120, 120, 120);

/// Figure 1's error panel: each series over the steps on a logarithmic axis, a legend inside.
fn draw_error_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    errors: &ErrorPanel,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let steps = errors
        .series
        .iter()
        .map(|(_, v)| v.len())
        .max()
        .unwrap_or(0);
    let values = errors.series.iter().flat_map(|(_, v)| v.iter().copied());
    let (lo, hi) = log_range(values);
    let mut chart = ChartBuilder::on(area)
        .caption(&errors.title, font(22))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(0.0..(steps.max(2) - 1) as f64, (lo..hi).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("step")
        .y_desc(errors.y_label.as_str())
        .x_labels(6)
        .x_label_formatter(&|v: &f64| format!("{v:.0}"))
        .y_label_formatter(&|v: &f64| short_number(*v))
        .label_style(font(13))
        .axis_desc_style(font(16))
        .bold_line_style(RGBColor(225, 225, 225))
        .light_line_style(TRANSPARENT)
        .draw()?;
    for (k, (name, values)) in errors.series.iter().enumerate() {
        let colour = SERIES_COLOURS[k % SERIES_COLOURS.len()];
        let mut first = true;
        for run in positive_runs(values) {
            let series = chart.draw_series(LineSeries::new(run, colour.stroke_width(1)))?;
            if std::mem::take(&mut first) {
                series.label(name.clone()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 24, y)], colour.stroke_width(3))
                });
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .label_font(font(15))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .draw()?;
    Ok(())
}

/// Runs of `(step, value)` over the finite positive values, split where a value is not.
fn positive_runs(values: &[f64]) -> Vec<Vec<(f64, f64)>> {
    let mut runs = vec![Vec::new()];
    for (i, &v) in values.iter().enumerate() {
        if v.is_finite() && v > 0.0 {
            runs.last_mut()
                .expect("one run at least")
                .push((i as f64, v));
        } else if !runs.last().expect("one run at least").is_empty() {
            runs.push(Vec::new());
        }
    }
    runs.retain(|run| !run.is_empty());
    runs
}

/// The arrows of a field as paths (shaft, then head), normalised as [`phase_portraits`] says.
fn arrow_paths(field: &[[f64; 4]], b: Bounds) -> Vec<Vec<[f64; 2]>> {
    let (w, h) = (b.width(), b.height());
    let unit: Vec<([f64; 2], [f64; 2], f64)> = field
        .iter()
        .filter(|a| a.iter().all(|v| v.is_finite()))
        .map(|a| {
            let d = [a[2] / w, a[3] / h];
            ([a[0], a[1]], d, d[0].hypot(d[1]))
        })
        .filter(|(_, _, m)| m.is_finite() && *m > 0.0)
        .collect();
    let max = unit.iter().fold(0.0_f64, |m, (_, _, v)| m.max(*v));
    if max == 0.0 {
        return Vec::new();
    }
    let spacing = 1.0 / (field.len() as f64).sqrt().max(1.0);
    let rotate = |[x, y]: [f64; 2], angle: f64| {
        let (s, c) = angle.sin_cos();
        [c * x - s * y, s * x + c * y]
    };
    let to_data = |p: [f64; 2], d: [f64; 2]| [p[0] + d[0] * w, p[1] + d[1] * h];
    unit.into_iter()
        .map(|(p, d, m)| {
            let length = 0.9 * spacing * (m / max).sqrt();
            let dir = [d[0] / m, d[1] / m];
            let shaft = [dir[0] * length, dir[1] * length];
            let tip = to_data(p, shaft);
            let back = [-dir[0] * 0.3 * length, -dir[1] * 0.3 * length];
            let left = rotate(back, 25f64.to_radians());
            let right = rotate(back, -25f64.to_radians());
            vec![p, tip, to_data(tip, left), tip, to_data(tip, right)]
        })
        .collect()
}

/// The parts of a polyline inside the box, cut at its edges. Non-finite points break the line.
fn clip_polyline(points: &[[f64; 2]], b: Bounds) -> Vec<Vec<(f64, f64)>> {
    let mut pieces = Vec::new();
    let mut current: Vec<(f64, f64)> = Vec::new();
    for pair in points.windows(2) {
        match clip_segment(pair[0], pair[1], b) {
            Some((t0, t1)) => {
                let at = |t: f64| {
                    (
                        pair[0][0] + t * (pair[1][0] - pair[0][0]),
                        pair[0][1] + t * (pair[1][1] - pair[0][1]),
                    )
                };
                if t0 > 0.0 || current.is_empty() {
                    if current.len() >= 2 {
                        pieces.push(std::mem::take(&mut current));
                    }
                    current = vec![at(t0)];
                }
                current.push(if t1 < 1.0 {
                    at(t1)
                } else {
                    (pair[1][0], pair[1][1])
                });
                if t1 < 1.0 {
                    pieces.push(std::mem::take(&mut current));
                }
            }
            None => {
                if current.len() >= 2 {
                    pieces.push(std::mem::take(&mut current));
                }
                current.clear();
            }
        }
    }
    if current.len() >= 2 {
        pieces.push(current);
    }
    pieces
}

/// Liang-Barsky: the parameter range `[t0, t1]` of the segment `p -> q` inside the box, if any.
fn clip_segment(p: [f64; 2], q: [f64; 2], b: Bounds) -> Option<(f64, f64)> {
    if !(p.iter().chain(&q).all(|v| v.is_finite())) {
        return None;
    }
    let d = [q[0] - p[0], q[1] - p[1]];
    let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
    for (step, room) in [
        (-d[0], p[0] - b.x.0),
        (d[0], b.x.1 - p[0]),
        (-d[1], p[1] - b.y.0),
        (d[1], b.y.1 - p[1]),
    ] {
        if step == 0.0 {
            if room < 0.0 {
                return None;
            }
        } else {
            let t = room / step;
            if step < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    (t0 <= t1).then_some((t0, t1))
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
    use super::*;

    fn linear(a: [[f64; 2]; 2]) -> impl Fn([f64; 2]) -> [f64; 2] {
        move |x| {
            [
                a[0][0] * x[0] + a[0][1] * x[1],
                a[1][0] * x[0] + a[1][1] * x[1],
            ]
        }
    }

    fn rollout(step: &impl Fn([f64; 2]) -> [f64; 2], x0: [f64; 2], n: usize) -> Vec<[f64; 2]> {
        std::iter::successors(Some(x0), |&x| Some(step(x)))
            .take(n)
            .collect()
    }

    /// Names of the files in `dir`, sorted.
    fn listing(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    /// Reads width and height from a PNG's signature and IHDR chunk.
    fn png_header_size(bytes: &[u8]) -> (u32, u32) {
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
        assert_eq!(&bytes[12..16], b"IHDR");
        let word = |at: usize| u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap());
        (word(16), word(20))
    }

    fn is_dark(p: &image::Rgb<u8>) -> bool {
        p.0.iter().all(|&c| c < 100)
    }

    #[test]
    fn vector_field_of_a_linear_map() {
        let a = [[0.9, 0.1], [-0.2, 0.8]];
        let bounds = Bounds {
            x: (-1.0, 1.0),
            y: (-2.0, 2.0),
        };
        let arrows = vector_field_grid(bounds, 2, linear(a));
        let points = [[-0.5, -1.0], [0.5, -1.0], [-0.5, 1.0], [0.5, 1.0]];
        assert_eq!(arrows.len(), 4);
        for (arrow, p) in arrows.iter().zip(points) {
            // (A - I) x
            let dx = (a[0][0] - 1.0) * p[0] + a[0][1] * p[1];
            let dy = a[1][0] * p[0] + (a[1][1] - 1.0) * p[1];
            let expected = [p[0], p[1], dx, dy];
            for (got, want) in arrow.iter().zip(expected) {
                assert!((got - want).abs() < 1e-12, "{arrow:?} vs {expected:?}");
            }
        }
        assert!(vector_field_grid(bounds, 0, linear(a)).is_empty());
        assert_eq!(vector_field_grid(bounds, 5, linear(a)).len(), 25);
    }

    #[test]
    fn common_bounds_cover_all_rollouts_with_margin() {
        let panels = [
            PhasePanel {
                rollouts: vec![vec![[0.0, 0.0], [1.0, 2.0]]],
                ..Default::default()
            },
            PhasePanel {
                rollouts: vec![vec![[-1.0, 4.0], [f64::NAN, 100.0], [f64::INFINITY, 0.0]]],
                ..Default::default()
            },
        ];
        let b = common_bounds(&panels, 0.1).unwrap();
        let close =
            |a: (f64, f64), e: (f64, f64)| (a.0 - e.0).abs() < 1e-12 && (a.1 - e.1).abs() < 1e-12;
        assert!(close(b.x, (-1.2, 1.2)), "{b:?}");
        assert!(close(b.y, (-0.4, 4.4)), "{b:?}");
        // A single point still gives a proper box.
        let b = Bounds::around([[3.0, 0.0]], 0.0).unwrap();
        assert!(
            b.x.0 < 3.0 && b.x.1 > 3.0 && b.y.0 < 0.0 && b.y.1 > 0.0,
            "{b:?}"
        );
        let err = common_bounds(&[PhasePanel::default()], 0.1).unwrap_err();
        assert!(err.to_string().contains("no finite point"), "{err}");
        assert!(Bounds::around([[0.0, 0.0]], -1.0).is_err());
    }

    #[test]
    fn rollouts_leaving_the_box_are_cut_at_its_edge() {
        let b = Bounds {
            x: (-1.0, 1.0),
            y: (-1.0, 1.0),
        };
        // In, out through the right edge, back in through it, then a gap at NaN.
        let line = [
            [0.0, 0.0],
            [0.5, 0.0],
            [3.0, 0.0],
            [0.5, 0.5],
            [0.0, 0.5],
            [f64::NAN, 0.0],
            [0.0, -0.5],
            [0.1, -0.5],
        ];
        let pieces = clip_polyline(&line, b);
        assert_eq!(pieces.len(), 3, "{pieces:?}");
        assert_eq!(pieces[0], vec![(0.0, 0.0), (0.5, 0.0), (1.0, 0.0)]);
        assert_eq!(pieces[1].len(), 3);
        assert!((pieces[1][0].0 - 1.0).abs() < 1e-12, "{pieces:?}");
        assert_eq!(pieces[2], vec![(0.0, -0.5), (0.1, -0.5)]);
        assert!(clip_polyline(&[[2.0, 2.0], [3.0, 3.0]], b).is_empty());
    }

    #[test]
    fn arrows_are_normalised_to_the_grid_spacing() {
        let b = Bounds {
            x: (0.0, 10.0),
            y: (0.0, 1.0),
        };
        // Two arrows, one 100 times the other (in box units): lengths 0.9 s and 0.09 s.
        let field = [
            [1.0, 0.5, 50.0, 0.0],
            [5.0, 0.5, 0.0, 0.05],
            [6.0, 0.5, 0.0, 0.0],
            [7.0, 0.5, f64::NAN, 0.0],
        ];
        let paths = arrow_paths(&field, b);
        assert_eq!(paths.len(), 2);
        let spacing = 1.0 / 2.0; // four arrows: a 2 x 2 grid
        let long = (paths[0][1][0] - paths[0][0][0]) / b.width();
        let short = (paths[1][1][1] - paths[1][0][1]) / b.height();
        assert!((long - 0.9 * spacing).abs() < 1e-12, "{long}");
        assert!((short - 0.09 * spacing).abs() < 1e-12, "{short}");
    }

    #[test]
    fn phase_portraits_write_png_and_svg() {
        let dir = tempfile::tempdir().unwrap();
        let stem = dir.path().join("figure1.pendulum");
        let stable = linear([[0.95, 0.1], [-0.1, 0.95]]);
        let unstable = linear([[1.05, 0.1], [-0.1, 1.05]]);
        let starts = [[1.0, 0.0], [-0.5, 0.8]];
        let truth = PhasePanel {
            title: "Ground truth".into(),
            field: Vec::new(),
            rollouts: starts.iter().map(|&x| rollout(&stable, x, 80)).collect(),
        };
        let bounds = common_bounds(std::slice::from_ref(&truth), 0.1).unwrap();
        let panels = [
            PhasePanel {
                title: "ICL".into(),
                field: vector_field_grid(bounds, 12, &unstable),
                rollouts: starts.iter().map(|&x| rollout(&unstable, x, 80)).collect(),
            },
            PhasePanel {
                field: vector_field_grid(bounds, 12, &stable),
                ..truth
            },
        ];
        let errors = ErrorPanel {
            title: "Error".into(),
            y_label: "mean |x - x_true|".into(),
            series: vec![
                (
                    "ICL".into(),
                    (0..80).map(|t| 1e-3 * 1.05f64.powi(t)).collect(),
                ),
                (
                    "LILAD".into(),
                    (0..80).map(|t| 1e-3 * 0.95f64.powi(t)).collect(),
                ),
            ],
        };
        let annotations = PhaseAnnotations {
            rollout_labels: vec!["x0 = (1, 0)".into(), "x0 = (-0.5, 0.8)".into()],
            field_label: "one step, x_t+1 - x_t".into(),
            errors: Some(errors),
            caption: vec!["Figure 1. A stable and an unstable map.".into()],
        };
        let files =
            phase_portraits(&stem, &panels, bounds, ["theta", "theta_dot"], &annotations).unwrap();
        let png = dir.path().join("figure1.pendulum.png");
        let svg = dir.path().join("figure1.pendulum.svg");
        assert_eq!(files, vec![png.clone(), svg.clone()]);
        assert_eq!(
            listing(dir.path()),
            ["figure1.pendulum.png", "figure1.pendulum.svg"]
        );

        // Two portraits and the error panel; under them the legend band and one caption line.
        let size = (
            3 * PANEL_SIZE.0,
            PANEL_SIZE.1 + HEATMAP_EDGE + 2 * PHASE_BAND,
        );
        let bytes = fs::read(&png).unwrap();
        assert_eq!(png_header_size(&bytes), size);
        let image = image::load_from_memory(&bytes).unwrap().to_rgb8();
        assert_eq!(image.dimensions(), size);
        // The titles are rendered: dark pixels in the caption band of each panel.
        for panel in 0..3 {
            let x0 = panel * PANEL_SIZE.0 + PANEL_SIZE.0 / 3;
            let dark = (x0..x0 + PANEL_SIZE.0 / 3)
                .flat_map(|x| (0..36).map(move |y| (x, y)))
                .filter(|&(x, y)| is_dark(image.get_pixel(x, y)))
                .count();
            assert!(
                dark > 20,
                "panel {panel}: title not drawn ({dark} dark pixels)"
            );
        }
        // The legend and the caption are rendered below the panels.
        for band in 0..2 {
            let y0 = PANEL_SIZE.1 + band * PHASE_BAND;
            let dark = (0..PANEL_SIZE.0)
                .flat_map(|x| (y0..y0 + PHASE_BAND).map(move |y| (x, y)))
                .filter(|&(x, y)| is_dark(image.get_pixel(x, y)))
                .count();
            assert!(dark > 20, "band {band}: nothing drawn ({dark} dark pixels)");
        }
        // The rollouts' colours are in the legend: the first one's dot.
        let blue = ROLLOUT_COLOURS[0];
        let legend_dot = (0..60)
            .flat_map(|x| (PANEL_SIZE.1..PANEL_SIZE.1 + PHASE_BAND).map(move |y| (x, y)))
            .any(|(x, y)| image.get_pixel(x, y).0 == [blue.0, blue.1, blue.2]);
        assert!(legend_dot, "the legend lacks the first rollout's colour");

        let text = fs::read_to_string(&svg).unwrap();
        assert!(text.starts_with("<svg"), "{}", &text[..40.min(text.len())]);
        for needle in [
            "ICL",
            "Ground truth",
            "theta_dot",
            "x0 = (-0.5, 0.8)",
            "one step, x_t+1 - x_t",
            "Figure 1. A stable and an unstable map.",
            "mean |x - x_true|",
            "LILAD",
            "</svg>",
        ] {
            assert!(text.contains(needle), "SVG lacks {needle}");
        }
    }

    #[test]
    fn phase_portraits_without_annotations_are_the_portraits_and_a_blank_band() {
        let dir = tempfile::tempdir().unwrap();
        let stem = dir.path().join("plain");
        let stable = linear([[0.9, 0.0], [0.0, 0.9]]);
        let panel = PhasePanel {
            title: "Ground truth".into(),
            field: Vec::new(),
            rollouts: vec![rollout(&stable, [1.0, 1.0], 20)],
        };
        let bounds = common_bounds(std::slice::from_ref(&panel), 0.1).unwrap();
        let annotations = PhaseAnnotations::default();
        phase_portraits(&stem, &[panel], bounds, ["x", "y"], &annotations).unwrap();
        let bytes = fs::read(dir.path().join("plain.png")).unwrap();
        let size = (PANEL_SIZE.0, PANEL_SIZE.1 + HEATMAP_EDGE + PHASE_BAND);
        assert_eq!(png_header_size(&bytes), size);
    }

    #[test]
    fn positive_runs_leave_gaps_at_values_a_log_axis_cannot_show() {
        let values = [0.0, 1.0, 2.0, f64::NAN, 3.0, -1.0, f64::INFINITY, 4.0];
        assert_eq!(
            positive_runs(&values),
            vec![
                vec![(1.0, 1.0), (2.0, 2.0)],
                vec![(4.0, 3.0)],
                vec![(7.0, 4.0)]
            ]
        );
        assert_eq!(log_range([0.0, f64::NAN].into_iter()), (1e-3, 1.0));
        let (lo, hi) = log_range([0.01, 10.0, -5.0].into_iter());
        assert!((lo - 0.01 / 1.5).abs() < 1e-15 && (hi - 15.0).abs() < 1e-12);
    }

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

    #[test]
    fn invalid_input_is_an_error_and_writes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let stem = dir.path().join("figure");
        let bounds = Bounds {
            x: (-1.0, 1.0),
            y: (-1.0, 1.0),
        };
        let err = phase_portraits(&stem, &[], bounds, ["x", "y"], &PhaseAnnotations::default())
            .unwrap_err();
        assert!(err.to_string().contains("no panels"), "{err}");
        let flat = Bounds {
            x: (1.0, 1.0),
            y: (-1.0, 1.0),
        };
        let err = phase_portraits(
            &stem,
            &[PhasePanel::default()],
            flat,
            ["x", "y"],
            &PhaseAnnotations::default(),
        )
        .unwrap_err();
        assert!(format!("{err:#}").contains("x range"), "{err:#}");

        let row = |label: &str, frames: Vec<Vec<f64>>| HeatmapRow {
            label: label.into(),
            frames,
        };
        let group = |rows: Vec<HeatmapRow>| HeatmapGroup {
            rows,
            scale: HeatmapScale::Diverging,
            bar_label: "u".into(),
        };
        let columns =
            |titles: &[&str]| -> Vec<String> { titles.iter().map(|t| t.to_string()).collect() };
        let err = heatmap_sequence(&stem, &[], &columns(&["t = 0"]), 2).unwrap_err();
        assert!(err.to_string().contains("no rows"), "{err}");
        let err = heatmap_sequence(&stem, &[group(vec![])], &columns(&["t = 0"]), 2).unwrap_err();
        assert!(err.to_string().contains("group 1 has no rows"), "{err}");
        let lilad = || group(vec![row("LILAD", vec![vec![0.0; 4]])]);
        let err = heatmap_sequence(&stem, &[lilad()], &[], 2).unwrap_err();
        assert!(err.to_string().contains("no columns"), "{err}");
        let err =
            heatmap_sequence(&stem, &[lilad()], &columns(&["t = 0", "t = 5"]), 2).unwrap_err();
        assert!(
            err.to_string()
                .contains("`LILAD` has 1 frames for 2 columns"),
            "{err}"
        );
        let groups = [group(vec![
            row("Ground truth", vec![vec![0.0; 4], vec![0.0; 4]]),
            row("ICL", vec![vec![0.0; 4], vec![0.0; 3]]),
        ])];
        let err = heatmap_sequence(&stem, &groups, &columns(&["step 0", "step 5\nt = 0.25"]), 2)
            .unwrap_err();
        assert!(
            err.to_string()
                .contains("row `ICL`, column `step 5 t = 0.25` has 3 values, expected 2 x 2 = 4"),
            "{err}"
        );
        let err = heatmap_sequence(&stem, &groups, &columns(&["a", "b"]), 0).unwrap_err();
        assert!(err.to_string().contains("grid size"), "{err}");

        assert!(listing(dir.path()).is_empty());
    }

    #[test]
    fn a_failed_write_leaves_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        // The target name is taken by a directory, so the final rename fails.
        fs::create_dir(dir.path().join("figure.png")).unwrap();
        fs::write(dir.path().join("figure.png").join("keep"), "x").unwrap();
        let groups = [HeatmapGroup {
            rows: vec![HeatmapRow {
                label: "a".into(),
                frames: vec![vec![1.0]],
            }],
            scale: HeatmapScale::Diverging,
            bar_label: "u".into(),
        }];
        let columns = ["t = 0".to_string()];
        let err = heatmap_sequence(&dir.path().join("figure"), &groups, &columns, 1).unwrap_err();
        assert!(format!("{err:#}").contains("figure.png"), "{err:#}");
        assert_eq!(listing(dir.path()), ["figure.png"]);
    }

    #[test]
    fn colour_map_is_diverging_and_symmetric() {
        assert_eq!(diverging_colour(0.0), RGBColor(247, 247, 247));
        assert_eq!(diverging_colour(-1.0), RGBColor(5, 48, 97));
        assert_eq!(diverging_colour(1.0), RGBColor(103, 0, 31));
        assert_eq!(diverging_colour(7.0), diverging_colour(1.0));
        assert_eq!(diverging_colour(f64::NAN), diverging_colour(0.0));
        let red = diverging_colour(0.6);
        let blue = diverging_colour(-0.6);
        assert!(red.0 > red.2 && blue.2 > blue.0);
    }

    #[test]
    fn error_colour_map_runs_from_white_to_dark() {
        assert_eq!(sequential_colour(0.0), RGBColor(252, 251, 253));
        assert_eq!(sequential_colour(1.0), RGBColor(63, 0, 125));
        assert_eq!(sequential_colour(-3.0), sequential_colour(0.0));
        assert_eq!(sequential_colour(f64::NAN), sequential_colour(0.0));
        let lightness = |c: RGBColor| u32::from(c.0) + u32::from(c.1) + u32::from(c.2);
        assert!(lightness(sequential_colour(0.3)) > lightness(sequential_colour(0.7)));
    }
}

/// One panel of line charts: a line per series over categorical x positions.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LinePanel {
    /// Title above the panel.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// Label of the y axis.
    pub y_label: String,
    /// The x positions' labels, left to right.
    pub x_ticks: Vec<String>,
    /// A logarithmic y axis (its non-positive values are left out).
    pub log_y: bool,
    /// One value per x position for each series, in the order of [`LineFigure::series`];
    /// a non-finite value leaves a gap.
    pub lines: Vec<Vec<f64>>,
}

/// Panels of line charts on a grid, one legend for all of them on top and a caption below.
#[derive(Debug, Clone, PartialEq)]
pub struct LineFigure {
    /// The series' names, in the order of each panel's `lines` (colours in this order).
    pub series: Vec<String>,
    /// The panels, row-major.
    pub panels: Vec<LinePanel>,
    /// Panels per row.
    pub columns: usize,
    /// Lines of text under the panels.
    pub caption: Vec<String>,
    /// The series drawn last, over the others.
    pub front: Option<usize>,
}

/// Width and height in pixels of one line panel.
const LINE_PANEL_SIZE: (u32, u32) = (330, 250);
/// Height of the legend band, and of each caption line.
const LINE_BAND: u32 = 34;

/// Draws `figure` to `<stem>.png` and `<stem>.svg`; returns the paths written.
pub fn line_panels(stem: &Path, figure: &LineFigure) -> Result<Vec<PathBuf>> {
    ensure!(
        figure.columns > 0 && !figure.panels.is_empty(),
        "a line figure needs at least one panel and one column"
    );
    for panel in &figure.panels {
        ensure!(
            panel.lines.len() == figure.series.len()
                && panel.lines.iter().all(|l| l.len() == panel.x_ticks.len()),
            "panel `{}`: one line per series, one value per x position",
            panel.title
        );
    }
    save(stem, figure)
}

impl LineFigure {
    fn rows(&self) -> usize {
        self.panels.len().div_ceil(self.columns)
    }
}

impl Figure for LineFigure {
    fn size(&self) -> (u32, u32) {
        let width = LINE_PANEL_SIZE.0 * self.columns as u32;
        let height = LINE_PANEL_SIZE.1 * self.rows() as u32
            + LINE_BAND * (1 + self.caption.len() as u32)
            + HEATMAP_EDGE;
        (width, height)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let width = self.size().0;
        let legend_height = LINE_BAND as i32;
        let grid_height = (LINE_PANEL_SIZE.1 * self.rows() as u32) as i32;
        let (legend, rest) = root.split_vertically(legend_height);
        let (grid, caption) = rest.split_vertically(grid_height);
        // Legend: a short line and the name of each series, left to right.
        let step = width as i32 / self.series.len().max(1) as i32;
        for (k, name) in self.series.iter().enumerate() {
            let colour = ROLLOUT_COLOURS[k % ROLLOUT_COLOURS.len()];
            let x = 16 + k as i32 * step;
            let y = legend_height / 2;
            legend.draw(&PathElement::new(
                vec![(x, y), (x + 28, y)],
                colour.stroke_width(3),
            ))?;
            legend.draw(&Text::new(
                name.clone(),
                (x + 36, y),
                font(15).pos(Pos::new(HPos::Left, VPos::Center)),
            ))?;
        }
        for (i, line) in self.caption.iter().enumerate() {
            caption.draw(&Text::new(
                line.clone(),
                (12, (i as u32 * LINE_BAND + LINE_BAND / 2) as i32),
                font(14).pos(Pos::new(HPos::Left, VPos::Center)),
            ))?;
        }
        let areas = grid.split_evenly((self.rows(), self.columns));
        for (area, panel) in areas.iter().zip(&self.panels) {
            draw_line_panel(area, panel, self.front)?;
        }
        Ok(())
    }
}

/// The range of the finite positive `values` on a logarithmic axis, widened a little.
fn log_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite() && *v > 0.0)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        return (1e-3, 1.0);
    }
    let (lo, hi) = if hi > lo {
        (lo, hi)
    } else {
        (lo / 2.0, hi * 2.0)
    };
    (lo / 1.5, hi * 1.5)
}

/// The y range of a panel's finite (for a log axis, positive) values, widened a little.
fn line_range(panel: &LinePanel) -> (f64, f64) {
    let values = panel.lines.iter().flatten().copied();
    if panel.log_y {
        return log_range(values);
    }
    let values: Vec<f64> = values.filter(|v| v.is_finite()).collect();
    let (lo, hi) = values
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if values.is_empty() {
        return (0.0, 1.0);
    }
    let span = if hi > lo { hi - lo } else { hi.abs().max(1.0) };
    ((lo - 0.08 * span).min(0.0), hi + 0.08 * span)
}

/// A tick label of at most three significant digits: `0.05`, `1.5e-4`, `2000`.
fn short_number(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if (1e-3..1e4).contains(&a) {
        let digits = (2 - a.log10().floor() as i32).max(0) as usize;
        let text = format!("{v:.digits$}");
        if text.contains('.') {
            text.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            text
        }
    } else {
        format!("{v:.1e}")
    }
}

fn draw_line_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    panel: &LinePanel,
    front: Option<usize>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let n = panel.x_ticks.len();
    let x_range = -0.3..(n.max(1) - 1) as f64 + 0.3;
    let (lo, hi) = line_range(panel);
    let ticks = panel.x_ticks.clone();
    let x_label = move |v: &f64| {
        let i = v.round();
        if (v - i).abs() < 1e-6 && i >= 0.0 {
            ticks.get(i as usize).cloned().unwrap_or_default()
        } else {
            String::new()
        }
    };
    let mut builder = ChartBuilder::on(area);
    builder
        .caption(&panel.title, font(15))
        .margin(8)
        .x_label_area_size(36)
        .y_label_area_size(58);
    let points = |line: &Vec<f64>| -> Vec<Vec<(f64, f64)>> {
        // Runs of drawable values; a gap at each value a log axis or the range cannot show.
        let mut runs = vec![Vec::new()];
        for (i, &v) in line.iter().enumerate() {
            if v.is_finite() && (!panel.log_y || v > 0.0) {
                runs.last_mut()
                    .expect("one run at least")
                    .push((i as f64, v));
            } else if !runs.last().expect("one run at least").is_empty() {
                runs.push(Vec::new());
            }
        }
        runs
    };
    macro_rules! plot {
        ($chart:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_labels(n.max(2))
                .x_label_formatter(&x_label)
                .y_labels(6)
                .y_label_formatter(&|v: &f64| short_number(*v))
                .x_desc(panel.x_label.as_str())
                .y_desc(panel.y_label.as_str())
                .label_style(font(12))
                .axis_desc_style(font(13))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()?;
            // The front series last, over the others.
            let order = (0..panel.lines.len())
                .filter(|&k| Some(k) != front)
                .chain(front.filter(|&k| k < panel.lines.len()));
            for k in order {
                let line = &panel.lines[k];
                let colour = ROLLOUT_COLOURS[k % ROLLOUT_COLOURS.len()];
                for run in points(line) {
                    chart.draw_series(LineSeries::new(run.clone(), colour.stroke_width(2)))?;
                    chart
                        .draw_series(run.into_iter().map(|p| Circle::new(p, 3, colour.filled())))?;
                }
            }
        }};
    }
    if panel.log_y {
        plot!(builder.build_cartesian_2d(x_range, (lo..hi).log_scale())?);
    } else {
        plot!(builder.build_cartesian_2d(x_range, lo..hi)?);
    }
    Ok(())
}
