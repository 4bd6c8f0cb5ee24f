//! Figure 3 and the benchmark's cost curves, [`line_panels`]: [`LinePanel`]s on a grid of
//! [`LineFigure::columns`] panels per row, each `330 x 250` pixels, with one line per series over
//! categorical x positions (a dot at each value, a gap at each value the axis cannot show, a
//! logarithmic y axis where `log_y`), one legend for all of them on top and the caption's lines
//! below, `34` pixels each. The series take the rollout colours in order; the
//! [`LineFigure::front`] series is drawn last, over the others.

use std::path::{Path, PathBuf};

use anyhow::{Result, ensure};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::draw::{Figure, ROLLOUT_COLOURS, font, log_range, save, short_number};
use super::heatmap::HEATMAP_EDGE;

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
