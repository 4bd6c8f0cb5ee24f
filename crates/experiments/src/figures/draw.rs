//! What every figure is drawn with: the embedded font and the text style in it, the rollout
//! colours, the two colour maps, the axis helpers, and `Figure` with `save`, which draws one to
//! `<stem>.png` and `<stem>.svg`, each through a temporary file renamed over the target.
//!
//! - [`sequential_colour`]: `s` in `[0, 1]` from white to dark purple (ColorBrewer Purples);
//!   [`diverging_colour`]: `s` in `[-1, 1]` from dark blue through white to dark red
//!   (ColorBrewer RdBu, reversed). Both clamp `s`, take NaN as 0 and run linearly between
//!   evenly spaced stops.
//! - `log_range`: the range of the finite positive values on a logarithmic axis, widened by a
//!   factor 1.5 on each side (`(1e-3, 1)` when there is none); `short_number`: a tick label of
//!   at most three significant digits.

use std::ffi::OsString;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result, ensure};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

/// The embedded font: DejaVu Sans cut down to printable ASCII, Greek and a few symbols.
static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans-subset.ttf");

/// The family every text element asks for.
const FONT_FAMILY: &str = "sans-serif";

/// Rollout colours, by rollout index: the same initial state gets the same colour in every panel.
pub(super) const ROLLOUT_COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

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
pub(super) trait Figure {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static;
}

/// Registers the embedded font once, under the families plotters may ask for.
pub(super) fn ensure_font() -> Result<()> {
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
pub(super) fn save(stem: &Path, figure: &impl Figure) -> Result<Vec<PathBuf>> {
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
pub(super) fn font(size: u32) -> TextStyle<'static> {
    (FONT_FAMILY, size).into_font().color(&BLACK)
}

/// The range of the finite positive `values` on a logarithmic axis, widened a little.
pub(super) fn log_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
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

/// A tick label of at most three significant digits: `0.05`, `1.5e-4`, `2000`.
pub(super) fn short_number(v: f64) -> String {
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

/// What the figures' tests share: the files a figure left and its PNG read back.
#[cfg(test)]
pub(super) mod test_support {
    use std::fs;
    use std::path::Path;

    /// Names of the files in `dir`, sorted.
    pub fn listing(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    /// Reads width and height from a PNG's signature and IHDR chunk.
    pub fn png_header_size(bytes: &[u8]) -> (u32, u32) {
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
        assert_eq!(&bytes[12..16], b"IHDR");
        let word = |at: usize| u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap());
        (word(16), word(20))
    }

    pub fn is_dark(p: &image::Rgb<u8>) -> bool {
        p.0.iter().all(|&c| c < 100)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
