//! Small PNG charts for the command-line tools: line charts, labelled bar
//! charts and histograms, laid out as panels side by side (or in a grid)
//! under an optional figure title. `mtro-stats plot` draws the MTRO paper's
//! kind of figure with it (N(R), P_offline(expert | R), the MGDT prior);
//! `mtro-run --plot` reuses it for scores per episode and HNS bars.
//!
//! Text uses an 8x8 bitmap font (ASCII), so no font file is needed.
//! Non-finite values are gaps: a NaN bar is not drawn, a NaN point breaks
//! its line.
//!
//! ```
//! use mtro_cli::plot::{Figure, Panel, Series};
//! let fig = Figure::new("Pong")
//!     .with_panel(Panel::bars("HNS", "game", "score", vec!["Pong".into()], vec![1.2]))
//!     .with_panel(Panel::lines(
//!         "score per episode", "episode", "score",
//!         vec![Series::new("mtro", vec![(0.0, -21.0), (1.0, 3.0)])],
//!     ));
//! let img = fig.render().unwrap();
//! assert_eq!(img.width(), 2 * fig.panel_width);
//! ```

use std::path::{Path, PathBuf};

use font8x8::UnicodeFonts;
use image::{Rgb, RgbImage};

/// Errors of building or writing a chart.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// A figure without panels.
    #[error("the figure has no panel to draw")]
    NoPanels,
    /// A panel without any finite value.
    #[error("panel {title:?} has no finite value to draw")]
    EmptyPanel {
        /// The panel's title.
        title: String,
    },
    /// Bars whose labels and values differ in number.
    #[error("panel {title:?}: {labels} labels for {values} values")]
    LabelCount {
        /// The panel's title.
        title: String,
        /// Number of labels.
        labels: usize,
        /// Number of values.
        values: usize,
    },
    /// A histogram with a non-positive or non-finite bin width.
    #[error("panel {title:?}: bin width {width}; expected a finite number > 0")]
    BinWidth {
        /// The panel's title.
        title: String,
        /// The width given.
        width: f64,
    },
    /// The PNG could not be written.
    #[error("{}: cannot write the PNG: {source}", path.display())]
    Write {
        /// The output file.
        path: PathBuf,
        /// The encoder's or file system's error.
        source: image::ImageError,
    },
}

/// One named line of a line chart.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend text (empty: no legend entry).
    pub name: String,
    /// `(x, y)` points, drawn in order.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// A series from its name and points.
    pub fn new(name: &str, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.into(),
            points,
        }
    }
}

/// What a panel shows.
#[derive(Debug, Clone, PartialEq)]
pub enum Content {
    /// Lines over a numeric x axis.
    Lines(Vec<Series>),
    /// One bar per label, over a categorical x axis.
    Bars {
        /// Bar labels (shown under the axis, thinned out when crowded).
        labels: Vec<String>,
        /// Bar heights.
        values: Vec<f64>,
    },
    /// Contiguous bars over a numeric x axis: bin `i` covers
    /// `[start + i width, start + (i + 1) width)`.
    Histogram {
        /// Left edge of the first bin.
        start: f64,
        /// Width of every bin.
        width: f64,
        /// Bin heights.
        values: Vec<f64>,
    },
}

/// One chart: a title, axis labels and its content.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// Title above the chart.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// Label of the y axis (drawn vertically).
    pub y_label: String,
    /// What is drawn.
    pub content: Content,
}

impl Panel {
    /// A line chart.
    pub fn lines(title: &str, x_label: &str, y_label: &str, series: Vec<Series>) -> Panel {
        Panel {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            content: Content::Lines(series),
        }
    }

    /// A bar chart with one label per bar.
    pub fn bars(
        title: &str,
        x_label: &str,
        y_label: &str,
        labels: Vec<String>,
        values: Vec<f64>,
    ) -> Panel {
        Panel {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            content: Content::Bars { labels, values },
        }
    }

    /// A histogram with bins of `width` from `start`.
    pub fn histogram(
        title: &str,
        x_label: &str,
        y_label: &str,
        start: f64,
        width: f64,
        values: Vec<f64>,
    ) -> Panel {
        Panel {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            content: Content::Histogram {
                start,
                width,
                values,
            },
        }
    }
}

/// A figure: panels in a grid of `columns` columns (default: one row).
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// Title over the whole figure (`None`: no title band).
    pub title: Option<String>,
    /// The panels, left to right, then top to bottom.
    pub panels: Vec<Panel>,
    /// Panels per row (0: all panels in one row).
    pub columns: usize,
    /// Width of one panel in pixels.
    pub panel_width: u32,
    /// Height of one panel in pixels.
    pub panel_height: u32,
}

const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);
const PALETTE: [Rgb<u8>; 6] = [
    Rgb([31, 119, 180]),
    Rgb([255, 127, 14]),
    Rgb([44, 160, 44]),
    Rgb([214, 39, 40]),
    Rgb([148, 103, 189]),
    Rgb([140, 86, 75]),
];
const TITLE_BAND: u32 = 30;

impl Figure {
    /// An empty figure with a title and 480 x 360 panels.
    pub fn new(title: &str) -> Figure {
        Figure {
            title: (!title.is_empty()).then(|| title.into()),
            panels: Vec::new(),
            columns: 0,
            panel_width: 480,
            panel_height: 360,
        }
    }

    /// Adds a panel.
    pub fn with_panel(mut self, panel: Panel) -> Figure {
        self.panels.push(panel);
        self
    }

    /// Draws the figure.
    pub fn render(&self) -> Result<RgbImage, PlotError> {
        if self.panels.is_empty() {
            return Err(PlotError::NoPanels);
        }
        let cols = if self.columns == 0 {
            self.panels.len()
        } else {
            self.columns.min(self.panels.len())
        };
        let rows = self.panels.len().div_ceil(cols);
        let top = if self.title.is_some() { TITLE_BAND } else { 0 };
        let mut img = RgbImage::from_pixel(
            self.panel_width * cols as u32,
            top + self.panel_height * rows as u32,
            WHITE,
        );
        if let Some(t) = &self.title {
            let scale = if text_width(t, 2) + 10 <= img.width() {
                2
            } else {
                1
            };
            let x = (img.width() as i64 - text_width(t, scale) as i64) / 2;
            draw_text(&mut img, t, x, 7, scale, BLACK);
        }
        for (i, p) in self.panels.iter().enumerate() {
            let ox = (i % cols) as u32 * self.panel_width;
            let oy = top + (i / cols) as u32 * self.panel_height;
            draw_panel(&mut img, p, ox, oy, self.panel_width, self.panel_height)?;
        }
        Ok(img)
    }

    /// Draws the figure and writes it as PNG.
    pub fn save_png(&self, path: &Path) -> Result<(), PlotError> {
        let img = self.render()?;
        img.save_with_format(path, image::ImageFormat::Png)
            .map_err(|source| PlotError::Write {
                path: path.into(),
                source,
            })
    }
}

/// Data bounds of a panel: x range, y range, and whether x is categorical.
fn bounds(p: &Panel) -> Result<(f64, f64, f64, f64), PlotError> {
    let empty = || PlotError::EmptyPanel {
        title: p.title.clone(),
    };
    let finite_minmax = |it: &mut dyn Iterator<Item = f64>| {
        it.filter(|v| v.is_finite())
            .fold(None, |acc: Option<(f64, f64)>, v| match acc {
                None => Some((v, v)),
                Some((a, b)) => Some((a.min(v), b.max(v))),
            })
    };
    match &p.content {
        Content::Lines(series) => {
            let pts = || {
                series
                    .iter()
                    .flat_map(|s| s.points.iter())
                    .filter(|(x, y)| x.is_finite() && y.is_finite())
            };
            let (x0, x1) = finite_minmax(&mut pts().map(|p| p.0)).ok_or_else(empty)?;
            let (y0, y1) = finite_minmax(&mut pts().map(|p| p.1)).ok_or_else(empty)?;
            Ok((x0, x1, y0, y1))
        }
        Content::Bars { labels, values } => {
            if labels.len() != values.len() {
                return Err(PlotError::LabelCount {
                    title: p.title.clone(),
                    labels: labels.len(),
                    values: values.len(),
                });
            }
            let (y0, y1) = finite_minmax(&mut values.iter().copied()).ok_or_else(empty)?;
            Ok((-0.5, values.len() as f64 - 0.5, y0.min(0.0), y1.max(0.0)))
        }
        Content::Histogram {
            start,
            width,
            values,
        } => {
            if !(width.is_finite() && *width > 0.0) {
                return Err(PlotError::BinWidth {
                    title: p.title.clone(),
                    width: *width,
                });
            }
            let (y0, y1) = finite_minmax(&mut values.iter().copied()).ok_or_else(empty)?;
            Ok((
                *start,
                start + width * values.len() as f64,
                y0.min(0.0),
                y1.max(0.0),
            ))
        }
    }
}

/// Tick positions at a 1-2-5 step covering `[lo, hi]`, and the decimals to print.
fn ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, usize) {
    let span = (hi - lo).max(1e-12);
    let raw = span / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil();
    let mut out = vec![];
    let mut i = first;
    while i * step <= hi + step * 1e-9 {
        out.push(i * step);
        i += 1.0;
    }
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10()).ceil() as usize
    };
    (out, decimals)
}

fn fmt_tick(v: f64, decimals: usize) -> String {
    let v = if v.abs() < 1e-12 { 0.0 } else { v };
    let a = v.abs();
    if a != 0.0 && !(1e-4..1e6).contains(&a) {
        format!("{v:.1e}")
    } else {
        format!("{v:.decimals$}")
    }
}

fn draw_panel(
    img: &mut RgbImage,
    p: &Panel,
    ox: u32,
    oy: u32,
    w: u32,
    h: u32,
) -> Result<(), PlotError> {
    let (mut x0, mut x1, mut y0, mut y1) = bounds(p)?;
    if x1 <= x0 {
        x0 -= 0.5;
        x1 += 0.5;
    }
    if y1 <= y0 {
        let d = if y0 == 0.0 { 1.0 } else { y0.abs() * 0.1 };
        y0 -= d;
        y1 += d;
    }
    if matches!(p.content, Content::Lines(_)) {
        let pad = (y1 - y0) * 0.05;
        y0 -= pad;
        y1 += pad;
    } else {
        y1 += (y1 - y0) * 0.05;
    }
    let (left, right, top, bottom) = (66i64, 14i64, 30i64, 44i64);
    let (px0, py0) = (ox as i64 + left, oy as i64 + top);
    let (pw, ph) = (w as i64 - left - right, h as i64 - top - bottom);
    let sx = |x: f64| px0 as f64 + (x - x0) / (x1 - x0) * pw as f64;
    let sy = |y: f64| (py0 + ph) as f64 - (y - y0) / (y1 - y0) * ph as f64;

    // title
    let scale = if text_width(&p.title, 2) as i64 <= w as i64 - 10 {
        2
    } else {
        1
    };
    let tx = ox as i64 + (w as i64 - text_width(&p.title, scale) as i64) / 2;
    draw_text(img, &p.title, tx, oy as i64 + 6, scale, BLACK);

    // y grid and ticks
    let (yt, yd) = ticks(y0, y1, 5);
    for v in &yt {
        let y = sy(*v).round() as i64;
        hline(img, px0, px0 + pw, y, GRID);
        let s = fmt_tick(*v, yd);
        draw_text(img, &s, px0 - 4 - text_width(&s, 1) as i64, y - 4, 1, BLACK);
    }
    // x ticks
    match &p.content {
        Content::Bars { labels, .. } => {
            let widest = labels.iter().map(|l| text_width(l, 1)).max().unwrap_or(8) as i64 + 6;
            let per = (pw / labels.len().max(1) as i64).max(1);
            let every = ((widest + per - 1) / per).max(1) as usize;
            for (i, l) in labels.iter().enumerate().step_by(every) {
                let x = sx(i as f64).round() as i64;
                vline(img, x, py0 + ph, py0 + ph + 3, BLACK);
                draw_text(
                    img,
                    l,
                    x - text_width(l, 1) as i64 / 2,
                    py0 + ph + 6,
                    1,
                    BLACK,
                );
            }
        }
        _ => {
            let (xt, xd) = ticks(x0, x1, 6);
            for v in &xt {
                let x = sx(*v).round() as i64;
                vline(img, x, py0, py0 + ph, GRID);
                vline(img, x, py0 + ph, py0 + ph + 3, BLACK);
                let s = fmt_tick(*v, xd);
                draw_text(
                    img,
                    &s,
                    x - text_width(&s, 1) as i64 / 2,
                    py0 + ph + 6,
                    1,
                    BLACK,
                );
            }
        }
    }

    // data
    match &p.content {
        Content::Bars { values, .. } => {
            let half = (pw as f64 / values.len() as f64 * 0.4).max(0.5);
            for (i, v) in values.iter().enumerate().filter(|(_, v)| v.is_finite()) {
                let xc = sx(i as f64);
                fill_rect(
                    img,
                    xc - half,
                    sy(*v),
                    xc + half,
                    sy(0.0f64.max(y0)),
                    PALETTE[0],
                );
            }
        }
        Content::Histogram {
            start,
            width,
            values,
        } => {
            for (i, v) in values.iter().enumerate().filter(|(_, v)| v.is_finite()) {
                let a = sx(start + width * i as f64);
                let b = sx(start + width * (i + 1) as f64);
                // keep a 1-pixel gap between wide bins, none between narrow ones
                let b = if b - a > 3.0 { b - 1.0 } else { b };
                fill_rect(img, a, sy(*v), b, sy(0.0f64.max(y0)), PALETTE[0]);
            }
        }
        Content::Lines(series) => {
            for (si, s) in series.iter().enumerate() {
                let c = PALETTE[si % PALETTE.len()];
                let mut prev: Option<(f64, f64)> = None;
                for &(x, y) in &s.points {
                    if !(x.is_finite() && y.is_finite()) {
                        prev = None;
                        continue;
                    }
                    let q = (sx(x), sy(y));
                    match prev {
                        Some(a) => line(img, a, q, c),
                        // a lone point still shows
                        None => fill_rect(img, q.0 - 1.0, q.1 - 1.0, q.0 + 1.0, q.1 + 1.0, c),
                    }
                    prev = Some(q);
                }
            }
            // legend, top right
            let named: Vec<_> = series
                .iter()
                .enumerate()
                .filter(|(_, s)| !s.name.is_empty())
                .collect();
            if !named.is_empty() {
                let lw = named
                    .iter()
                    .map(|(_, s)| text_width(&s.name, 1))
                    .max()
                    .unwrap() as i64
                    + 24;
                let lx = px0 + pw - lw - 4;
                for (row, (si, s)) in named.iter().enumerate() {
                    let ly = py0 + 6 + row as i64 * 12;
                    let c = PALETTE[si % PALETTE.len()];
                    fill_rect(
                        img,
                        lx as f64,
                        ly as f64 + 3.0,
                        lx as f64 + 14.0,
                        ly as f64 + 5.0,
                        c,
                    );
                    draw_text(img, &s.name, lx + 18, ly, 1, BLACK);
                }
            }
        }
    }

    // axes frame
    hline(img, px0, px0 + pw, py0 + ph, BLACK);
    vline(img, px0, py0, py0 + ph, BLACK);
    // axis labels
    let xl = ox as i64 + left + (pw - text_width(&p.x_label, 1) as i64) / 2;
    draw_text(img, &p.x_label, xl, py0 + ph + 20, 1, BLACK);
    let yl = py0 + (ph + text_width(&p.y_label, 1) as i64) / 2;
    draw_text_vertical(img, &p.y_label, ox as i64 + 6, yl, BLACK);
    Ok(())
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn hline(img: &mut RgbImage, x0: i64, x1: i64, y: i64, c: Rgb<u8>) {
    for x in x0..=x1 {
        put(img, x, y, c);
    }
}

fn vline(img: &mut RgbImage, x: i64, y0: i64, y1: i64, c: Rgb<u8>) {
    for y in y0.min(y1)..=y0.max(y1) {
        put(img, x, y, c);
    }
}

fn fill_rect(img: &mut RgbImage, x0: f64, y0: f64, x1: f64, y1: f64, c: Rgb<u8>) {
    let (xa, xb) = (x0.min(x1).round() as i64, x0.max(x1).round() as i64);
    let (ya, yb) = (y0.min(y1).round() as i64, y0.max(y1).round() as i64);
    for y in ya..=yb {
        for x in xa..=xb {
            put(img, x, y, c);
        }
    }
}

/// A 2-pixel-wide line (Bresenham, doubled vertically).
fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
    let (mut x, mut y) = (a.0.round() as i64, a.1.round() as i64);
    let (x1, y1) = (b.0.round() as i64, b.1.round() as i64);
    let (dx, dy) = ((x1 - x).abs(), -(y1 - y).abs());
    let (stx, sty) = (if x < x1 { 1 } else { -1 }, if y < y1 { 1 } else { -1 });
    let mut err = dx + dy;
    loop {
        put(img, x, y, c);
        put(img, x, y + 1, c);
        if x == x1 && y == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += stx;
        }
        if e2 <= dx {
            err += dx;
            y += sty;
        }
    }
}

fn glyph(ch: char) -> [u8; 8] {
    font8x8::BASIC_FONTS
        .get(ch)
        .or_else(|| font8x8::BASIC_FONTS.get('?'))
        .unwrap_or([0; 8])
}

/// Width in pixels of `s` drawn at `scale` (8 pixels per character).
pub fn text_width(s: &str, scale: u32) -> u32 {
    s.chars().count() as u32 * 8 * scale
}

fn draw_text(img: &mut RgbImage, s: &str, x: i64, y: i64, scale: u32, c: Rgb<u8>) {
    let sc = scale as i64;
    for (i, ch) in s.chars().enumerate() {
        let g = glyph(ch);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 1 {
                    for dy in 0..sc {
                        for dx in 0..sc {
                            put(
                                img,
                                x + (i as i64 * 8 + col) * sc + dx,
                                y + row as i64 * sc + dy,
                                c,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Text rotated 90 degrees counter-clockwise, starting at the bottom (`y`).
fn draw_text_vertical(img: &mut RgbImage, s: &str, x: i64, y: i64, c: Rgb<u8>) {
    for (i, ch) in s.chars().enumerate() {
        let g = glyph(ch);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..8i64 {
                if bits >> col & 1 == 1 {
                    put(img, x + row as i64, y - (i as i64 * 8 + col), c);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_steps() {
        assert_eq!(
            ticks(0.0, 10.0, 5),
            (vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0], 0)
        );
        let (t, d) = ticks(0.0, 0.3, 5);
        assert_eq!((t.len(), d), (4, 1)); // step 0.1
        let (t, d) = ticks(0.0, 0.08, 4);
        assert_eq!((t.len(), d), (5, 2)); // step 0.02
        assert_eq!(fmt_tick(0.05, 2), "0.05");
    }

    #[test]
    fn bars_draw_where_the_values_are() {
        let fig = Figure {
            title: None,
            columns: 0,
            panel_width: 200,
            panel_height: 150,
            panels: vec![Panel::bars(
                "",
                "",
                "",
                vec!["a".into(), "b".into()],
                vec![0.0, 4.0],
            )],
        };
        let img = fig.render().unwrap();
        let blue = |x: u32| {
            (0..150)
                .filter(|&y| *img.get_pixel(x, y) == PALETTE[0])
                .count()
        };
        // plot area x 66..186: bar "a" (height 0) around x 96, bar "b" around x 156
        assert!(blue(96) <= 2, "a zero bar is (almost) flat");
        assert!(blue(156) > 50, "the tall bar is tall");
    }

    #[test]
    fn errors() {
        assert!(matches!(
            Figure::new("x").render(),
            Err(PlotError::NoPanels)
        ));
        let f = Figure::new("x").with_panel(Panel::bars("b", "", "", vec![], vec![f64::NAN]));
        assert!(matches!(f.render(), Err(PlotError::LabelCount { .. })));
        let f =
            Figure::new("x").with_panel(Panel::histogram("h", "", "", 0.0, 1.0, vec![f64::NAN]));
        assert!(matches!(f.render(), Err(PlotError::EmptyPanel { .. })));
        let f = Figure::new("x").with_panel(Panel::histogram("h", "", "", 0.0, 0.0, vec![1.0]));
        assert!(matches!(f.render(), Err(PlotError::BinWidth { .. })));
    }
}
