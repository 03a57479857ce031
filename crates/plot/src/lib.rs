//! Line charts to PNG: a grid of panels, each with any number of series (lines, steps or
//! markers, optionally with a shaded band such as a confidence interval), drawn with plotters'
//! bitmap backend and encoded with `png`.
//!
//! Text is rendered by plotters' pure-Rust `ab_glyph` feature, which needs a TrueType font
//! registered at run time: the first of [`FONT_PATHS`] that exists (or `$VLA_RL_PLOT_FONT`), so
//! nothing links fontconfig or freetype. Without one, [`write_png`] says which paths it tried and
//! how to install DejaVu (`scripts/setup.sh` does it when run as root).
//!
//! ```no_run
//! use plot::{Panel, Series};
//! // Success vs env steps with a shaded 95% interval.
//! let sft = Series::line("sft", vec![(0.0, 0.1), (1e4, 0.3)])
//!     .band(vec![(0.0, 0.05, 0.2), (1e4, 0.2, 0.4)]);
//! let panel = Panel::new("success", "env steps", "success rate").series(sft).y_range(0.0, 1.0);
//! plot::write_png("success.png".as_ref(), "lift_blue_can", &[panel], 1).unwrap();
//! ```

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{bail, ensure, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};

/// Pixel size of one panel (the legend strip under it included).
pub const PANEL_SIZE: (u32, u32) = (560, 360);
/// Height of the figure title above the grid.
const TITLE_HEIGHT: u32 = 36;
/// Height of one line of legend entries under a panel.
const LEGEND_LINE: u32 = 20;
const FONT: &str = "sans-serif";

/// Where a TrueType font is looked for, in order (Debian/Ubuntu, Arch, Fedora, macOS).
pub const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
    "/usr/share/fonts/truetype/freefont/FreeSans.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "/Library/Fonts/Arial.ttf",
];

/// Environment variable naming a TTF to use instead of [`FONT_PATHS`].
pub const FONT_ENV: &str = "VLA_RL_PLOT_FONT";

/// Distinct colours (series i of a panel gets colour i mod 10 unless it names one), readable on
/// white.
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// How a series' points are drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Style {
    /// Straight segments between consecutive points.
    Line,
    /// A step function: each value holds until the next point's x.
    Steps,
    /// A circle at each point, unconnected.
    Markers,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    pub label: String,
    /// (x, y), drawn in this order.
    pub points: Vec<(f64, f64)>,
    /// (x, lo, hi): a shaded band in the series' colour (e.g. a Wilson interval).
    pub band: Option<Vec<(f64, f64, f64)>>,
    pub style: Style,
    /// Palette index (mod 10); `None`: the series' position in its panel. Fix it to keep one
    /// quantity in one colour across panels that do not all have the same series.
    pub colour: Option<usize>,
}

impl Series {
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>, style: Style) -> Self {
        Self { label: label.into(), points, band: None, style, colour: None }
    }

    pub fn line(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self::new(label, points, Style::Line)
    }

    pub fn steps(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self::new(label, points, Style::Steps)
    }

    pub fn markers(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Self::new(label, points, Style::Markers)
    }

    /// Adds a shaded band of (x, lo, hi).
    pub fn band(mut self, band: Vec<(f64, f64, f64)>) -> Self {
        self.band = Some(band);
        self
    }

    /// Draws the series in palette colour `index` (mod 10).
    pub fn colour(mut self, index: usize) -> Self {
        self.colour = Some(index);
        self
    }

    fn rgb(&self, position: usize) -> RGBColor {
        PALETTE[self.colour.unwrap_or(position) % PALETTE.len()]
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Fixed y axis (lo, hi); `None`: the data's range plus 5% each side.
    pub y_range: Option<(f64, f64)>,
}

impl Panel {
    pub fn new(title: impl Into<String>, x_label: impl Into<String>, y_label: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            y_range: None,
        }
    }

    pub fn series(mut self, series: Series) -> Self {
        self.series.push(series);
        self
    }

    pub fn y_range(mut self, lo: f64, hi: f64) -> Self {
        self.y_range = Some((lo, hi));
        self
    }
}

/// Draws `panels` in a grid of `columns` columns (row by row) under `title` and writes a PNG.
/// Each panel is [`PANEL_SIZE`] pixels; a panel with more than one series gets a legend strip.
pub fn write_png(path: &Path, title: &str, panels: &[Panel], columns: usize) -> Result<()> {
    let (width, height, rgb) = render(title, panels, columns)?;
    let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().with_context(|| format!("writing {}", path.display()))?;
    writer.write_image_data(&rgb).with_context(|| format!("writing {}", path.display()))?;
    writer.finish().with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// The figure as (width, height, RGB8 pixels, row-major).
pub fn render(title: &str, panels: &[Panel], columns: usize) -> Result<(u32, u32, Vec<u8>)> {
    ensure!(!panels.is_empty(), "plot {title:?}: no panels to draw");
    ensure!(columns > 0, "plot {title:?}: columns must be ≥ 1");
    for panel in panels {
        check(title, panel)?;
    }
    ensure_font()?;
    let columns = columns.min(panels.len());
    let rows = panels.len().div_ceil(columns);
    let (width, height) = (PANEL_SIZE.0 * columns as u32, TITLE_HEIGHT + PANEL_SIZE.1 * rows as u32);
    let mut rgb = vec![0u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_error)?;
        let (top, grid) = root.split_vertically(TITLE_HEIGHT);
        top.draw_text(
            title,
            &TextStyle::from((FONT, 22).into_font()).pos(Pos::new(HPos::Center, VPos::Center)),
            (width as i32 / 2, TITLE_HEIGHT as i32 / 2),
        )
        .map_err(draw_error)?;
        for (area, panel) in grid.split_evenly((rows, columns)).iter().zip(panels) {
            draw_panel(area, panel).with_context(|| format!("plot {title:?}, panel {:?}", panel.title))?;
        }
        root.present().map_err(draw_error)?;
    }
    Ok((width, height, rgb))
}

fn draw_error<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("drawing failed: {e:?}")
}

/// Every point finite, bands ordered, something to draw: checked before any drawing so the error
/// names the series and the point.
fn check(title: &str, panel: &Panel) -> Result<()> {
    let where_ = |s: &Series| format!("plot {title:?}, panel {:?}, series {:?}", panel.title, s.label);
    ensure!(!panel.series.is_empty(), "plot {title:?}, panel {:?}: no series", panel.title);
    for s in &panel.series {
        ensure!(!s.points.is_empty(), "{}: no points", where_(s));
        if let Some(i) = s.points.iter().position(|(x, y)| !x.is_finite() || !y.is_finite()) {
            bail!("{}: point {i} is {:?} (every x and y must be finite)", where_(s), s.points[i]);
        }
        if let Some(band) = &s.band {
            ensure!(!band.is_empty(), "{}: empty band", where_(s));
            for (i, &(x, lo, hi)) in band.iter().enumerate() {
                ensure!(
                    x.is_finite() && lo.is_finite() && hi.is_finite() && lo <= hi,
                    "{}: band point {i} is (x {x}, lo {lo}, hi {hi}) (finite, lo ≤ hi)",
                    where_(s)
                );
            }
        }
    }
    if let Some((lo, hi)) = panel.y_range {
        ensure!(
            lo.is_finite() && hi.is_finite() && lo < hi,
            "plot {title:?}, panel {:?}: y_range ({lo}, {hi}) must be finite with lo < hi",
            panel.title
        );
    }
    Ok(())
}

/// (lo, hi) of the values, widened when they are all equal so the axis has a span.
fn span(values: impl Iterator<Item = f64>, pad_fraction: f64) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if hi - lo < 1e-12 {
        let pad = if lo.abs() > 1e-12 { lo.abs() * 0.05 } else { 0.5 };
        return (lo - pad, hi + pad);
    }
    let pad = (hi - lo) * pad_fraction;
    (lo - pad, hi + pad)
}

fn draw_panel(area: &DrawingArea<BitMapBackend<'_>, Shift>, panel: &Panel) -> Result<()> {
    let xs = panel.series.iter().flat_map(|s| {
        s.points.iter().map(|p| p.0).chain(s.band.iter().flatten().map(|b| b.0)).collect::<Vec<_>>()
    });
    let (x0, x1) = span(xs, 0.0);
    let (y0, y1) = panel.y_range.unwrap_or_else(|| {
        let ys = panel.series.iter().flat_map(|s| {
            s.points
                .iter()
                .map(|p| p.1)
                .chain(s.band.iter().flatten().flat_map(|b| [b.1, b.2]))
                .collect::<Vec<_>>()
        });
        span(ys, 0.05)
    });

    // The legend gets its own strip under the chart, so it never hides data.
    let legend_lines = if panel.series.len() > 1 { legend_layout(panel).1 } else { 0 };
    let (chart_area, legend_area) = area.split_vertically(PANEL_SIZE.1 - LEGEND_LINE * legend_lines as u32);
    let mut chart = ChartBuilder::on(&chart_area)
        .caption(&panel.title, (FONT, 16))
        .margin(10)
        .x_label_area_size(38)
        .y_label_area_size(52)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(draw_error)?;
    chart
        .configure_mesh()
        .x_desc(&panel.x_label)
        .y_desc(&panel.y_label)
        .x_label_formatter(&|x| compact_number(*x))
        .label_style((FONT, 12))
        .axis_desc_style((FONT, 13))
        .light_line_style(RGBColor(245, 245, 245))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()
        .map_err(draw_error)?;

    // Bands first, so every line stays visible on top of them.
    for (i, s) in panel.series.iter().enumerate() {
        if let Some(band) = &s.band {
            let colour = s.rgb(i);
            let outline: Vec<(f64, f64)> = band
                .iter()
                .map(|&(x, _, hi)| (x, hi))
                .chain(band.iter().rev().map(|&(x, lo, _)| (x, lo)))
                .collect();
            chart
                .draw_series(std::iter::once(Polygon::new(outline, colour.mix(0.18).filled())))
                .map_err(draw_error)?;
        }
    }
    for (i, s) in panel.series.iter().enumerate() {
        let colour = s.rgb(i);
        let stroke = colour.stroke_width(2);
        match s.style {
            Style::Line => {
                chart.draw_series(LineSeries::new(s.points.iter().copied(), stroke)).map_err(draw_error)?;
            }
            Style::Steps => {
                let mut path = Vec::with_capacity(2 * s.points.len());
                for (k, &(x, y)) in s.points.iter().enumerate() {
                    if k > 0 {
                        path.push((x, s.points[k - 1].1));
                    }
                    path.push((x, y));
                }
                chart.draw_series(LineSeries::new(path, stroke)).map_err(draw_error)?;
            }
            Style::Markers => {
                chart
                    .draw_series(s.points.iter().map(|&p| Circle::new(p, 4, colour.filled())))
                    .map_err(draw_error)?;
            }
        }
    }
    if legend_lines > 0 {
        draw_legend(&legend_area, panel)?;
    }
    Ok(())
}

/// A tick label that stays short on wide axes: 20000 -> "20k", 1250000 -> "1.25M", 0.25 ->
/// "0.25" (env-step axes otherwise read "20000.0").
pub fn compact_number(v: f64) -> String {
    if !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    let (scaled, suffix) = match a {
        a if a >= 1e9 => (v / 1e9, "G"),
        a if a >= 1e6 => (v / 1e6, "M"),
        a if a >= 1e3 => (v / 1e3, "k"),
        _ => (v, ""),
    };
    // Two decimals after a suffix (ticks are round numbers); below 1000, four significant digits.
    let decimals =
        if !suffix.is_empty() || a == 0.0 { 2 } else { (3 - a.log10().floor() as i32).clamp(0, 9) as usize };
    let mut s = format!("{scaled:.decimals$}");
    if s.contains('.') {
        s = s.trim_end_matches('0').trim_end_matches('.').to_string();
    }
    if s == "-0" {
        s = "0".into();
    }
    s + suffix
}

/// Legend entry widths and the number of lines they wrap into.
fn legend_layout(panel: &Panel) -> (Vec<i32>, usize) {
    // ~7 px per character at size 13 plus the 22 px sample and a gap; wrapping is approximate.
    let widths: Vec<i32> =
        panel.series.iter().map(|s| 22 + 8 + 7 * s.label.chars().count() as i32 + 18).collect();
    let (mut lines, mut x) = (1, 10);
    for &w in &widths {
        if x + w > PANEL_SIZE.0 as i32 - 10 && x > 10 {
            lines += 1;
            x = 10;
        }
        x += w;
    }
    (widths, lines)
}

fn draw_legend(area: &DrawingArea<BitMapBackend<'_>, Shift>, panel: &Panel) -> Result<()> {
    let (widths, _) = legend_layout(panel);
    let text = TextStyle::from((FONT, 13).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
    let (mut x, mut y) = (10, LEGEND_LINE as i32 / 2);
    for (i, (s, w)) in panel.series.iter().zip(widths).enumerate() {
        if x + w > PANEL_SIZE.0 as i32 - 10 && x > 10 {
            x = 10;
            y += LEGEND_LINE as i32;
        }
        let colour = s.rgb(i);
        match s.style {
            Style::Markers => area.draw(&Circle::new((x + 11, y), 4, colour.filled())),
            Style::Line | Style::Steps => {
                area.draw(&PathElement::new(vec![(x, y), (x + 22, y)], colour.stroke_width(2)))
            }
        }
        .map_err(draw_error)?;
        area.draw_text(&s.label, &text, (x + 30, y)).map_err(draw_error)?;
        x += w;
    }
    Ok(())
}

/// The first existing file of `$VLA_RL_PLOT_FONT` (if set) and `candidates`.
pub fn find_font(candidates: &[&str]) -> Result<PathBuf> {
    let from_env = std::env::var_os(FONT_ENV).map(PathBuf::from);
    let tried: Vec<PathBuf> = from_env.into_iter().chain(candidates.iter().map(PathBuf::from)).collect();
    match tried.iter().find(|p| p.is_file()) {
        Some(p) => Ok(p.clone()),
        None => bail!(
            "no TrueType font for plot text; tried {} (and ${FONT_ENV}, unset or missing). \
             Fix: `apt-get install fonts-dejavu-core` (scripts/setup.sh does it as root), or point \
             {FONT_ENV} at any .ttf file",
            tried.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        ),
    }
}

/// Registers the font with plotters once per process (ab_glyph keeps a `'static` reference, so
/// the file's bytes are leaked once, a few hundred KB).
fn ensure_font() -> Result<()> {
    static REGISTERED: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let path = find_font(FONT_PATHS).map_err(|e| e.to_string())?;
            let bytes = std::fs::read(&path).map_err(|e| format!("reading {}: {e}", path.display()))?;
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            register_font(FONT, FontStyle::Normal, bytes)
                .map_err(|_| format!("{}: not a TrueType/OpenType font", path.display()))
        })
        .clone()
        .map_err(anyhow::Error::msg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_png(path: &Path) -> (u32, u32, Vec<u8>) {
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb);
        buf.truncate(info.buffer_size());
        (info.width, info.height, buf)
    }

    fn count_colour(rgb: &[u8], colour: RGBColor) -> usize {
        rgb.chunks_exact(3).filter(|p| p == &[colour.0, colour.1, colour.2]).count()
    }

    #[test]
    fn writes_a_grid_that_is_not_blank() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("fig.png");
        let sine: Vec<(f64, f64)> = (0..50).map(|i| (i as f64, (i as f64 / 8.0).sin())).collect();
        let panels = [
            Panel::new("one series", "x", "y").series(Series::line("sin", sine.clone())),
            Panel::new("three", "step", "value")
                .series(Series::line("rate", vec![(0.0, 0.2), (10.0, 0.5), (20.0, 0.7)]).band(vec![
                    (0.0, 0.1, 0.3),
                    (10.0, 0.4, 0.6),
                    (20.0, 0.6, 0.8),
                ]))
                .series(Series::steps("gripper", vec![(0.0, 0.0), (8.0, 1.0), (20.0, 1.0)]))
                .series(Series::markers("events", vec![(8.0, 0.5)]))
                .series(Series::line("fixed colour", vec![(0.0, 0.9), (20.0, 0.9)]).colour(15))
                .y_range(0.0, 1.0),
            Panel::new("third", "x", "y").series(Series::markers("constant", vec![(1.0, 2.0), (1.0, 2.0)])),
        ];
        write_png(&path, "a figure", &panels, 2).unwrap();
        let (w, h, rgb) = read_png(&path);
        assert_eq!((w, h), (2 * PANEL_SIZE.0, TITLE_HEIGHT + 2 * PANEL_SIZE.1));
        let white = count_colour(&rgb, WHITE);
        assert!(white < (w * h) as usize * 97 / 100, "mostly blank: {white} of {} white", w * h);
        // The first three series colours appear (lines, steps, markers), and the fixed one
        // (15 mod 10) instead of its position's (3).
        for c in [PALETTE[0], PALETTE[1], PALETTE[2], PALETTE[5]] {
            assert!(count_colour(&rgb, c) > 20, "colour {c:?} missing");
        }
        assert_eq!(count_colour(&rgb, PALETTE[3]), 0);
        // Text was rendered: dark anti-aliased pixels exist beyond the black axes.
        let greys =
            rgb.chunks_exact(3).filter(|p| p[0] == p[1] && p[1] == p[2] && p[0] > 30 && p[0] < 200).count();
        assert!(greys > 200, "{greys} grey pixels: no text?");
    }

    #[test]
    fn bad_input_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.png");
        let err = |panels: &[Panel]| format!("{:#}", write_png(&path, "fig", panels, 1).unwrap_err());
        let e = err(&[Panel::new("p", "x", "y").series(Series::line("empty", vec![]))]);
        assert!(e.contains("panel \"p\"") && e.contains("series \"empty\": no points"), "{e}");
        let e =
            err(&[Panel::new("p", "x", "y").series(Series::line("s", vec![(0.0, 1.0), (1.0, f64::NAN)]))]);
        assert!(e.contains("series \"s\": point 1 is (1.0, NaN)"), "{e}");
        let bad_band = Series::line("s", vec![(0.0, 1.0)]).band(vec![(0.0, 2.0, 1.0)]);
        let e = err(&[Panel::new("p", "x", "y").series(bad_band)]);
        assert!(e.contains("band point 0") && e.contains("lo 2"), "{e}");
        let e = err(&[Panel::new("p", "x", "y")]);
        assert!(e.contains("panel \"p\": no series"), "{e}");
        let e = err(&[]);
        assert!(e.contains("no panels"), "{e}");
        let e =
            err(&[Panel::new("p", "x", "y").series(Series::line("s", vec![(0.0, 1.0)])).y_range(1.0, 1.0)]);
        assert!(e.contains("y_range (1, 1)"), "{e}");
        assert!(!path.exists(), "nothing is written on error");
    }

    #[test]
    fn tick_labels_are_compact() {
        let cases = [
            (0.0, "0"),
            (20000.0, "20k"),
            (12500.0, "12.5k"),
            (1280.0, "1.28k"),
            (1_250_000.0, "1.25M"),
            (3e9, "3G"),
            (999.0, "999"),
            (40.0, "40"),
            (0.25, "0.25"),
            (0.0001, "0.0001"),
            (-5000.0, "-5k"),
            (-0.0, "0"),
        ];
        for (v, want) in cases {
            assert_eq!(compact_number(v), want, "{v}");
        }
    }

    #[test]
    fn a_missing_font_names_the_paths_and_the_fix() {
        let err = find_font(&["/nonexistent/a.ttf", "/nonexistent/b.ttf"]);
        // $VLA_RL_PLOT_FONT, when set to a real font, would win: only check the message otherwise.
        if std::env::var_os(FONT_ENV).is_none() {
            let e = err.unwrap_err().to_string();
            assert!(e.contains("/nonexistent/a.ttf, /nonexistent/b.ttf"), "{e}");
            assert!(e.contains("apt-get install fonts-dejavu-core") && e.contains(FONT_ENV), "{e}");
        }
    }
}
