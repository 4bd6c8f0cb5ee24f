//! The paper's figures, drawn from plain data so they do not depend on how the models are built.
//!
//! - [`phase_portraits`]: Figure 1, phase portraits of a two-dimensional system side by side
//!   (for the pendulum: ICL, LILAD, ground truth), each with its vector field and rollouts, all
//!   in one bounding box.
//! - [`heatmap_sequence`]: Figure 2, snapshots of a field on a square grid (the reaction-diffusion
//!   surrogate), one row per method and one column per time step, on one shared colour scale.
//!
//! Every figure is written twice, as `<stem>.png` and `<stem>.svg`. Each file is first written
//! to a hidden temporary file in the same directory and then renamed over the target, so a
//! reader never sees half a figure and a failed drawing leaves no file behind.
//!
//! Text is drawn with a subset of DejaVu Sans embedded in the binary (`xtask/assets`, with its
//! licence), so the PNGs have their titles and labels on a machine without any fonts installed.
//! The SVGs name the `sans-serif` family and leave the glyphs to the viewer.

use std::ffi::OsString;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, Result, ensure};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{FontStyle, register_font};

/// The embedded font: DejaVu Sans cut down to printable ASCII, Greek and a few symbols.
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans-subset.ttf");

/// The family every text element asks for.
const FONT_FAMILY: &str = "sans-serif";

/// Width and height in pixels of one phase-portrait panel.
const PANEL_SIZE: (u32, u32) = (480, 500);

/// Side in pixels of one heatmap, its margin included.
const HEATMAP_CELL: u32 = 160;
/// Width of the column of row labels left of the heatmaps.
const HEATMAP_LABEL_WIDTH: u32 = 140;
/// Height of the row of `t = k` titles above the heatmaps.
const HEATMAP_TITLE_HEIGHT: u32 = 36;
/// Width of the colour bar with its tick labels.
const HEATMAP_BAR_WIDTH: u32 = 120;
/// Blank band below the heatmaps.
const HEATMAP_BOTTOM: u32 = 12;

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
/// Errors, before anything is written, on an empty panel list or an invalid box.
pub fn phase_portraits(
    path_stem: &Path,
    panels: &[PhasePanel],
    bounds: Bounds,
    labels: [&str; 2],
) -> Result<Vec<PathBuf>> {
    ensure!(!panels.is_empty(), "phase portraits: no panels to draw");
    bounds.validate().context("phase portraits")?;
    let width = u32::try_from(panels.len())
        .ok()
        .and_then(|n| n.checked_mul(PANEL_SIZE.0))
        .context("phase portraits: too many panels")?;
    save(
        path_stem,
        &PhaseFigure {
            panels,
            bounds,
            labels,
            size: (width, PANEL_SIZE.1),
        },
    )
}

/// One row of Figure 2.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HeatmapRow {
    /// Label left of the row (`Ground truth`, `LILAD`, `ICL`).
    pub label: String,
    /// One frame per time, each `grid * grid` values in row-major order: value `r * grid + c`
    /// is drawn in row `r` from the top, column `c` from the left.
    pub frames: Vec<Vec<f64>>,
}

/// Figure 2: a grid of heatmaps, one row per entry of `rows`, one column per entry of `times`
/// (titled `t = k`), each a `grid x grid` field. All share one diverging colour scale,
/// symmetric around 0 (blue negative, white 0, red positive) and running to the largest
/// finite absolute value over all frames, shown by a colour bar on the right. Non-finite values
/// are grey. Writes `<path_stem>.png` and `<path_stem>.svg` and returns their paths.
///
/// Errors, before anything is written, when `rows`, `times` or `grid` is empty or zero, when a
/// row has not one frame per time, or when a frame has not `grid * grid` values.
pub fn heatmap_sequence(
    path_stem: &Path,
    rows: &[HeatmapRow],
    times: &[usize],
    grid: usize,
) -> Result<Vec<PathBuf>> {
    ensure!(!rows.is_empty(), "heatmap sequence: no rows to draw");
    ensure!(!times.is_empty(), "heatmap sequence: no times to draw");
    ensure!(
        grid > 0,
        "heatmap sequence: the grid size must be at least 1"
    );
    let cells = grid
        .checked_mul(grid)
        .context("heatmap sequence: grid too large")?;
    for row in rows {
        ensure!(
            row.frames.len() == times.len(),
            "heatmap sequence: row `{}` has {} frames for {} times",
            row.label,
            row.frames.len(),
            times.len()
        );
        for (frame, t) in row.frames.iter().zip(times) {
            ensure!(
                frame.len() == cells,
                "heatmap sequence: row `{}`, frame t = {t} has {} values, expected {grid} x {grid} = {cells}",
                row.label,
                frame.len()
            );
        }
    }
    let limit = rows
        .iter()
        .flat_map(|row| row.frames.iter().flatten())
        .filter(|v| v.is_finite())
        .fold(0.0_f64, |m, v| m.max(v.abs()));
    let limit = if limit > 0.0 { limit } else { 1.0 };
    let size = (|| {
        let cols = u32::try_from(times.len()).ok()?;
        let nrows = u32::try_from(rows.len()).ok()?;
        let width = cols
            .checked_mul(HEATMAP_CELL)?
            .checked_add(HEATMAP_LABEL_WIDTH + HEATMAP_BAR_WIDTH)?;
        let height = nrows
            .checked_mul(HEATMAP_CELL)?
            .checked_add(HEATMAP_TITLE_HEIGHT + HEATMAP_BOTTOM)?;
        Some((width, height))
    })()
    .context("heatmap sequence: too many rows or times")?;
    save(
        path_stem,
        &HeatmapFigure {
            rows,
            times,
            grid,
            limit,
            size,
        },
    )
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
    let pos = (s + 1.0) * 0.5 * (STOPS.len() - 1) as f64;
    let i = (pos.floor() as usize).min(STOPS.len() - 2);
    let f = pos - i as f64;
    let mix = |a: u8, b: u8| (f64::from(a) + f * (f64::from(b) - f64::from(a))).round() as u8;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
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

/// A hidden temporary path beside `target`, ending in the same extension (the PNG encoder picks
/// the format from it).
fn temporary_beside(target: &Path) -> PathBuf {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let name = target
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let extension = target
        .extension()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    target.with_file_name(format!(
        ".{name}.tmp-{}-{n}.{extension}",
        std::process::id()
    ))
}

/// Removes its file when dropped, unless [`Temporary::commit`] renamed it into place.
struct Temporary(Option<PathBuf>);

impl Temporary {
    fn commit(mut self, target: &Path) -> Result<()> {
        let path = self.0.take().expect("committed once");
        if let Err(err) = fs::rename(&path, target) {
            let _ = fs::remove_file(&path);
            return Err(err).with_context(|| format!("cannot write {}", target.display()));
        }
        Ok(())
    }
}

impl Drop for Temporary {
    fn drop(&mut self) {
        if let Some(path) = self.0.take() {
            let _ = fs::remove_file(path);
        }
    }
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

    // The guard is declared first so that it is dropped last: the bitmap backend saves on drop
    // when drawing failed half-way, and the guard then removes what it saved.
    let tmp = temporary_beside(&png);
    let guard = Temporary(Some(tmp.clone()));
    {
        let root = BitMapBackend::new(&tmp, size).into_drawing_area();
        root.fill(&WHITE)?;
        figure.draw(&root)?;
        root.present()
            .with_context(|| format!("cannot write {}", png.display()))?;
    }
    guard.commit(&png)?;

    let mut text = String::new();
    {
        let root = SVGBackend::with_string(&mut text, size).into_drawing_area();
        root.fill(&WHITE)?;
        figure.draw(&root)?;
        root.present()?;
    }
    let tmp = temporary_beside(&svg);
    let guard = Temporary(Some(tmp.clone()));
    fs::write(&tmp, text).with_context(|| format!("cannot write {}", svg.display()))?;
    guard.commit(&svg)?;

    Ok(vec![png, svg])
}

/// Text style in the embedded font.
fn font(size: u32) -> TextStyle<'static> {
    (FONT_FAMILY, size).into_font().color(&BLACK)
}

/// Draws `text` centred in `area`.
fn centred_text<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    text: &str,
    size: u32,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let (w, h) = area.dim_in_pixel();
    let style = font(size).pos(Pos::new(HPos::Center, VPos::Center));
    area.draw(&Text::new(
        text.to_string(),
        ((w / 2) as i32, (h / 2) as i32),
        style,
    ))?;
    Ok(())
}

struct PhaseFigure<'a> {
    panels: &'a [PhasePanel],
    bounds: Bounds,
    labels: [&'a str; 2],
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
        let b = self.bounds;
        let areas = root.split_evenly((1, self.panels.len()));
        for (area, panel) in areas.iter().zip(self.panels) {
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

            let arrow_style = RGBColor(120, 120, 120).stroke_width(1);
            let arrows: Vec<Vec<(f64, f64)>> = arrow_paths(&panel.field, b)
                .iter()
                .flat_map(|path| clip_polyline(path, b))
                .collect();
            chart.draw_series(
                arrows
                    .into_iter()
                    .map(|path| PathElement::new(path, arrow_style)),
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
        }
        Ok(())
    }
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

struct HeatmapFigure<'a> {
    rows: &'a [HeatmapRow],
    times: &'a [usize],
    grid: usize,
    limit: f64,
    size: (u32, u32),
}

impl Figure for HeatmapFigure<'_> {
    fn size(&self) -> (u32, u32) {
        self.size
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let cols = self.times.len() as u32;
        let nrows = self.rows.len() as u32;
        let (main, bar) = root.split_horizontally(HEATMAP_LABEL_WIDTH + cols * HEATMAP_CELL);
        let (top, body) = main.split_vertically(HEATMAP_TITLE_HEIGHT);
        let (body, _) = body.split_vertically(nrows * HEATMAP_CELL);

        let (_, titles) = top.split_horizontally(HEATMAP_LABEL_WIDTH);
        for (area, t) in titles
            .split_evenly((1, self.times.len()))
            .iter()
            .zip(self.times)
        {
            centred_text(area, &format!("t = {t}"), 18)?;
        }

        let (labels, maps) = body.split_horizontally(HEATMAP_LABEL_WIDTH);
        for (area, row) in labels
            .split_evenly((self.rows.len(), 1))
            .iter()
            .zip(self.rows)
        {
            centred_text(area, &row.label, 18)?;
        }

        let cells = maps.split_evenly((self.rows.len(), self.times.len()));
        let frames = self.rows.iter().flat_map(|row| row.frames.iter());
        for (area, frame) in cells.iter().zip(frames) {
            self.draw_frame(area, frame)?;
        }

        self.draw_colour_bar(&bar)
    }
}

impl HeatmapFigure<'_> {
    /// One heatmap, inset by a small margin and framed.
    fn draw_frame<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        frame: &[f64],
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
            let colour = if value.is_finite() {
                diverging_colour(value / self.limit)
            } else {
                NOT_FINITE
            };
            area.draw(&Rectangle::new(
                [(edge(c), edge(r)), (edge(c + 1), edge(r + 1))],
                colour.filled(),
            ))?;
        }
        area.draw(&Rectangle::new(
            [(inset, inset), (inset + side, inset + side)],
            BLACK.stroke_width(1),
        ))?;
        Ok(())
    }

    /// The colour bar, from `-limit` to `limit`, with tick labels on its left.
    fn draw_colour_bar<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let limit = self.limit;
        let mut chart = ChartBuilder::on(area)
            .margin_top(HEATMAP_TITLE_HEIGHT + 6)
            .margin_bottom(HEATMAP_BOTTOM + 6)
            .margin_right(24)
            .y_label_area_size(72)
            .build_cartesian_2d(0.0..1.0, -limit..limit)?;
        let format = |v: &f64| tick_label(*v, limit);
        chart
            .configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .y_labels(5)
            .y_label_formatter(&format)
            .label_style(font(13))
            .draw()?;
        const SLICES: usize = 128;
        chart.draw_series((0..SLICES).map(|k| {
            let lo = -limit + 2.0 * limit * k as f64 / SLICES as f64;
            let hi = -limit + 2.0 * limit * (k + 1) as f64 / SLICES as f64;
            let colour = diverging_colour((lo + hi) / limit * 0.5);
            Rectangle::new([(0.0, lo), (1.0, hi)], colour.filled())
        }))?;
        chart.draw_series(std::iter::once(Rectangle::new(
            [(0.0, -limit), (1.0, limit)],
            BLACK.stroke_width(1),
        )))?;
        Ok(())
    }
}

/// A tick label short enough for the colour bar: fixed point for moderate scales, otherwise
/// scientific.
fn tick_label(v: f64, limit: f64) -> String {
    if v.abs() < limit * 1e-9 {
        "0".to_string()
    } else if (1e-2..1e4).contains(&limit) {
        format!("{v:.2}")
    } else {
        format!("{v:.1e}")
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
        let files = phase_portraits(&stem, &panels, bounds, ["theta", "theta_dot"]).unwrap();
        let png = dir.path().join("figure1.pendulum.png");
        let svg = dir.path().join("figure1.pendulum.svg");
        assert_eq!(files, vec![png.clone(), svg.clone()]);
        assert_eq!(
            listing(dir.path()),
            ["figure1.pendulum.png", "figure1.pendulum.svg"]
        );

        let bytes = fs::read(&png).unwrap();
        assert_eq!(png_header_size(&bytes), (2 * PANEL_SIZE.0, PANEL_SIZE.1));
        let image = image::load_from_memory(&bytes).unwrap().to_rgb8();
        assert_eq!(image.dimensions(), (2 * PANEL_SIZE.0, PANEL_SIZE.1));
        // The titles are rendered: dark pixels in the caption band of each panel.
        for panel in 0..2 {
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

        let text = fs::read_to_string(&svg).unwrap();
        assert!(text.starts_with("<svg"), "{}", &text[..40.min(text.len())]);
        for needle in ["ICL", "Ground truth", "theta_dot", "</svg>"] {
            assert!(text.contains(needle), "SVG lacks {needle}");
        }
    }

    #[test]
    fn heatmaps_write_png_and_svg_on_one_scale() {
        let dir = tempfile::tempdir().unwrap();
        let stem = dir.path().join("figure2");
        let grid = 4;
        let frame = |scale: f64| -> Vec<f64> {
            (0..grid * grid)
                .map(|i| scale * (i as f64 - 7.5) / 7.5)
                .collect()
        };
        // ICL diverges: its last frame sets the scale and has a NaN.
        let mut icl_last = frame(2.0);
        icl_last[5] = f64::NAN;
        let rows = [
            HeatmapRow {
                label: "Ground truth".into(),
                frames: vec![frame(1.0), frame(0.5)],
            },
            HeatmapRow {
                label: "LILAD".into(),
                frames: vec![frame(1.0), frame(0.4)],
            },
            HeatmapRow {
                label: "ICL".into(),
                frames: vec![frame(1.0), icl_last],
            },
        ];
        let files = heatmap_sequence(&stem, &rows, &[0, 20], grid).unwrap();
        assert_eq!(listing(dir.path()), ["figure2.png", "figure2.svg"]);
        let width = HEATMAP_LABEL_WIDTH + 2 * HEATMAP_CELL + HEATMAP_BAR_WIDTH;
        let height = HEATMAP_TITLE_HEIGHT + 3 * HEATMAP_CELL + HEATMAP_BOTTOM;
        let bytes = fs::read(&files[0]).unwrap();
        assert_eq!(png_header_size(&bytes), (width, height));
        let image = image::load_from_memory(&bytes).unwrap().to_rgb8();
        assert_eq!(image.dimensions(), (width, height));

        // Pixel at the centre of value (r, c) of the heatmap in row `row`, column `col`.
        let side = HEATMAP_CELL - 12;
        let pixel = |row: u32, col: u32, r: u32, c: u32| {
            let x = HEATMAP_LABEL_WIDTH + col * HEATMAP_CELL + 6 + (2 * c + 1) * side / 8;
            let y = HEATMAP_TITLE_HEIGHT + row * HEATMAP_CELL + 6 + (2 * r + 1) * side / 8;
            image.get_pixel(x, y).0
        };
        let rgb = |c: RGBColor| [c.0, c.1, c.2];
        // Last value of the ICL frame at t = 20 is the scale's top: darkest red, bottom right.
        assert_eq!(pixel(2, 1, 3, 3), rgb(diverging_colour(1.0)));
        // First value is its bottom, in the top-left corner.
        assert_eq!(pixel(2, 1, 0, 0), rgb(diverging_colour(-1.0)));
        // The NaN (index 5: row 1, column 1) is grey.
        assert_eq!(pixel(2, 1, 1, 1), rgb(NOT_FINITE));
        // Ground truth at t = 0 is on the same scale, so half as strong.
        assert_eq!(pixel(0, 0, 3, 3), rgb(diverging_colour(0.5)));
        // Titles and labels are rendered.
        let dark = (HEATMAP_LABEL_WIDTH..HEATMAP_LABEL_WIDTH + HEATMAP_CELL)
            .flat_map(|x| (0..HEATMAP_TITLE_HEIGHT).map(move |y| (x, y)))
            .filter(|&(x, y)| is_dark(image.get_pixel(x, y)))
            .count();
        assert!(dark > 20, "title not drawn ({dark} dark pixels)");

        let text = fs::read_to_string(&files[1]).unwrap();
        for needle in ["t = 0", "t = 20", "Ground truth", "LILAD", "ICL"] {
            assert!(text.contains(needle), "SVG lacks {needle}");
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
        let err = phase_portraits(&stem, &[], bounds, ["x", "y"]).unwrap_err();
        assert!(err.to_string().contains("no panels"), "{err}");
        let flat = Bounds {
            x: (1.0, 1.0),
            y: (-1.0, 1.0),
        };
        let err = phase_portraits(&stem, &[PhasePanel::default()], flat, ["x", "y"]).unwrap_err();
        assert!(format!("{err:#}").contains("x range"), "{err:#}");

        let row = |label: &str, frames: Vec<Vec<f64>>| HeatmapRow {
            label: label.into(),
            frames,
        };
        let err = heatmap_sequence(&stem, &[], &[0], 2).unwrap_err();
        assert!(err.to_string().contains("no rows"), "{err}");
        let err = heatmap_sequence(&stem, &[row("LILAD", vec![vec![0.0; 4]])], &[], 2).unwrap_err();
        assert!(err.to_string().contains("no times"), "{err}");
        let err =
            heatmap_sequence(&stem, &[row("LILAD", vec![vec![0.0; 4]])], &[0, 5], 2).unwrap_err();
        assert!(
            err.to_string().contains("`LILAD` has 1 frames for 2 times"),
            "{err}"
        );
        let rows = [
            row("Ground truth", vec![vec![0.0; 4], vec![0.0; 4]]),
            row("ICL", vec![vec![0.0; 4], vec![0.0; 3]]),
        ];
        let err = heatmap_sequence(&stem, &rows, &[0, 5], 2).unwrap_err();
        assert!(
            err.to_string()
                .contains("row `ICL`, frame t = 5 has 3 values, expected 2 x 2 = 4"),
            "{err}"
        );
        let err = heatmap_sequence(&stem, &rows, &[0, 5], 0).unwrap_err();
        assert!(err.to_string().contains("grid size"), "{err}");

        assert!(listing(dir.path()).is_empty());
    }

    #[test]
    fn a_failed_write_leaves_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        // The target name is taken by a directory, so the final rename fails.
        fs::create_dir(dir.path().join("figure.png")).unwrap();
        fs::write(dir.path().join("figure.png").join("keep"), "x").unwrap();
        let rows = [HeatmapRow {
            label: "a".into(),
            frames: vec![vec![1.0]],
        }];
        let err = heatmap_sequence(&dir.path().join("figure"), &rows, &[0], 1).unwrap_err();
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
}
