//! Figure 1, [`phase_portraits`]: phase portraits of a two-dimensional system side by side, each
//! `480 x 500` pixels in one common box ([`Bounds`]), with its vector field as normalised arrows
//! (length `0.9 * spacing * sqrt(m / m_max)` in units of the box) and its rollouts (one colour
//! per rollout index, cut at the edge of the box); right of them the error panel (each series
//! over the steps on a logarithmic axis, a gap at every value that is not finite and positive),
//! below them a legend band and the caption's lines, `30` pixels each.
//!
//! [`common_bounds`] gives the box of the rollouts and [`vector_field_grid`] the arrows
//! `[x, y, dx, dy]` of a one-step map on an `n x n` grid over it, `(dx, dy) = step(x) - x`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, ensure};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::draw::{Figure, ROLLOUT_COLOURS, font, log_range, save, short_number};
use super::heatmap::HEATMAP_EDGE;

/// Width and height in pixels of one phase-portrait panel.
const PANEL_SIZE: (u32, u32) = (480, 500);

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

#[cfg(test)]
mod tests {
    use std::fs;

    use super::*;
    use crate::figures::draw::test_support::{is_dark, listing, png_header_size};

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
}
