//! The paper's figures, drawn from plain data so they do not depend on how the models are built.
//!
//! - [`phase_portraits`]: Figure 1, phase portraits of a two-dimensional system side by side
//!   (for the pendulum: ICL, LILAD, ground truth), each with its vector field and rollouts, all
//!   in one bounding box, then the methods' errors over time; a legend and a caption below.
//! - [`heatmap_sequence`]: Figure 2, snapshots of a field on a square grid (the reaction-diffusion
//!   surrogate), one row per method and one column per time step, in groups of rows that share
//!   a colour scale (the fields on one, their errors on another).
//! - [`line_panels`]: Figure 3 (the stress sweep: each system's MAE and share of diverged
//!   rollouts along each axis) and the benchmark's cost curves, panels of line charts on a grid
//!   with one legend on top and a caption below.
//!
//! Every figure is written twice, as `<stem>.png` and `<stem>.svg`. Each file is first written
//! to a hidden temporary file in the same directory and then renamed over the target, so a
//! reader never sees half a figure and a failed drawing leaves no file behind.
//!
//! Text is drawn with a subset of DejaVu Sans embedded in the binary (`assets/` of this crate, with
//! its licence), so the PNGs have their titles and labels on a machine without any fonts installed.
//! The SVGs name the `sans-serif` family and leave the glyphs to the viewer.
//!
//! Each figure has a module of its own (`phase`, `heatmap`, `lines`) and is drawn with what
//! `draw` provides: the font, the colours and colour maps, and the writing of the two files.
//! [`run`] draws Figures 1 and 2 from a reproduction run's models.

mod draw;
mod heatmap;
mod lines;
mod phase;
pub mod run;

pub use draw::{diverging_colour, sequential_colour};
pub use heatmap::{HeatmapGroup, HeatmapRow, HeatmapScale, heatmap_sequence};
pub use lines::{LineFigure, LinePanel, line_panels};
pub use phase::{
    Bounds, ErrorPanel, PhaseAnnotations, PhasePanel, common_bounds, phase_portraits,
    vector_field_grid,
};
