//! Charts for the command-line tools, drawn with `plotters`: line charts
//! (with optional confidence bands), bar series over a numeric axis
//! (histograms), horizontal labelled bars and interval estimates, laid out as
//! panels in a grid under an optional figure title, with one legend for the
//! whole figure below the panels (never on top of the data).
//! `mtro-stats plot` draws the MTRO paper's kind of figure with it (N(R),
//! P_offline(expert | R), the MGDT prior); `mtro-run --plot` its summary's
//! charts.
//!
//! [`Figure::save`] writes the PNG, an SVG beside it and the numbers behind
//! the chart as CSV, so that a chart can be redrawn in another tool. Text
//! uses DejaVu Sans, compiled into the binary (`crates/cli/data/fonts`,
//! Bitstream Vera licence), so no system font is needed. Colours follow the
//! names: a series, bar panel or interval row with the same name has the same
//! colour in every panel of a figure. Non-finite values are gaps: a NaN bar
//! is not drawn, a NaN point breaks its line.
//!
//! ```
//! use mtro_cli::plot::{Figure, Panel, Series};
//! let fig = Figure::new("Pong")
//!     .with_panel(Panel::bars("HNS", "score", "game", vec!["Pong".into()], vec![1.2]))
//!     .with_panel(Panel::lines(
//!         "score per episode", "episode", "score",
//!         vec![Series::new("mtro", vec![(0.0, -21.0), (1.0, 3.0)])],
//!     ));
//! let img = fig.render().unwrap();
//! assert_eq!(img.width(), 2 * fig.panel_width);
//! assert!(fig.to_csv().contains("score per episode,mtro,1,,3,,"));
//! ```

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle};

/// DejaVu Sans, the charts' only font.
const FONT: &[u8] = include_bytes!("../data/fonts/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

/// Height of the figure's title band in pixels.
pub const TITLE_BAND: u32 = 30;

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
    /// The embedded font could not be registered.
    #[error("the embedded chart font cannot be loaded: {0}")]
    Font(String),
    /// The drawing library failed.
    #[error("cannot draw the chart: {0}")]
    Draw(String),
    /// The PNG could not be encoded or written.
    #[error("{}: cannot write the PNG: {source}", path.display())]
    Write {
        /// The output file.
        path: PathBuf,
        /// The encoder's or file system's error.
        source: image::ImageError,
    },
    /// The SVG or CSV could not be written.
    #[error("{}: cannot write: {source}", path.display())]
    Io {
        /// The output file.
        path: PathBuf,
        /// The file system's error.
        source: std::io::Error,
    },
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Style {
    /// A line through the points.
    Line,
    /// A bar of this width centred on each point's x, from 0 to its y.
    Bars {
        /// Bar width in x units.
        width: f64,
    },
}

/// One named series of a chart over a numeric x axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend text (empty: no legend entry).
    pub name: String,
    /// `(x, y)` points, drawn in order.
    pub points: Vec<(f64, f64)>,
    /// A confidence band `(low, high)` per point (empty: none), drawn shaded.
    pub band: Vec<(f64, f64)>,
    /// Line or bars.
    pub style: Style,
}

impl Series {
    /// A line from its name and points.
    pub fn new(name: &str, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.into(),
            points,
            band: Vec::new(),
            style: Style::Line,
        }
    }

    /// Adds a confidence band, one `(low, high)` per point.
    pub fn with_band(mut self, band: Vec<(f64, f64)>) -> Series {
        self.band = band;
        self
    }

    /// Draws the series as bars of `width` centred on the points.
    pub fn as_bars(mut self, width: f64) -> Series {
        self.style = Style::Bars { width };
        self
    }
}

/// One row of an interval-estimate panel.
#[derive(Debug, Clone, PartialEq)]
pub struct Interval {
    /// Row label (and colour key), e.g. a strategy.
    pub label: String,
    /// Point estimate.
    pub point: f64,
    /// Lower end.
    pub low: f64,
    /// Upper end.
    pub high: f64,
}

/// What a panel shows.
#[derive(Debug, Clone, PartialEq)]
pub enum Content {
    /// Series over a numeric x axis.
    Series(Vec<Series>),
    /// One horizontal bar per label (labels on the y axis, top to bottom),
    /// in the colour of the panel's `color_key`.
    Bars {
        /// Bar labels.
        labels: Vec<String>,
        /// Bar lengths.
        values: Vec<f64>,
    },
    /// rliable's interval estimates: per row a bar from low to high with a
    /// tick at the point estimate (rows top to bottom).
    Intervals(Vec<Interval>),
}

/// One chart: a title, axis labels and its content.
#[derive(Debug, Clone, PartialEq)]
pub struct Panel {
    /// Title above the chart.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// Label of the y axis.
    pub y_label: String,
    /// What is drawn.
    pub content: Content,
    /// Colour key of [`Content::Bars`] (`None`: the first colour).
    pub color_key: Option<String>,
    /// Fixed y range (`None`: from the data).
    pub y_range: Option<(f64, f64)>,
}

impl Panel {
    fn with(title: &str, x_label: &str, y_label: &str, content: Content) -> Panel {
        Panel {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            content,
            color_key: None,
            y_range: None,
        }
    }

    /// A chart of series (lines, bars, bands).
    pub fn lines(title: &str, x_label: &str, y_label: &str, series: Vec<Series>) -> Panel {
        Panel::with(title, x_label, y_label, Content::Series(series))
    }

    /// Horizontal bars, one per label; `x_label` names the values.
    pub fn bars(
        title: &str,
        x_label: &str,
        y_label: &str,
        labels: Vec<String>,
        values: Vec<f64>,
    ) -> Panel {
        Panel::with(title, x_label, y_label, Content::Bars { labels, values })
    }

    /// A histogram with bins of `width` from `start` (bin `i` covers
    /// `[start + i width, start + (i + 1) width)`).
    pub fn histogram(
        title: &str,
        x_label: &str,
        y_label: &str,
        start: f64,
        width: f64,
        values: Vec<f64>,
    ) -> Panel {
        let points = values
            .iter()
            .enumerate()
            .map(|(i, &v)| (start + (i as f64 + 0.5) * width, v))
            .collect();
        Panel::lines(
            title,
            x_label,
            y_label,
            vec![Series::new("", points).as_bars(width)],
        )
    }

    /// Interval estimates, one row per entry.
    pub fn intervals(title: &str, x_label: &str, rows: Vec<Interval>) -> Panel {
        Panel::with(title, x_label, "", Content::Intervals(rows))
    }

    /// Sets the colour key of a bar panel.
    pub fn with_color_key(mut self, key: &str) -> Panel {
        self.color_key = Some(key.into());
        self
    }

    /// Fixes the y range.
    pub fn with_y_range(mut self, low: f64, high: f64) -> Panel {
        self.y_range = Some((low, high));
        self
    }

    fn rows(&self) -> usize {
        match &self.content {
            Content::Series(_) => 0,
            Content::Bars { labels, .. } => labels.len(),
            Content::Intervals(r) => r.len(),
        }
    }

    fn row_labels(&self) -> Vec<&str> {
        match &self.content {
            Content::Series(_) => Vec::new(),
            Content::Bars { labels, .. } => labels.iter().map(String::as_str).collect(),
            Content::Intervals(r) => r.iter().map(|i| i.label.as_str()).collect(),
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
    /// Height of one panel in pixels (at least; panels of many bars grow).
    pub panel_height: u32,
    /// Names that take the first colours, in this order (e.g. every
    /// strategy of a run, so that a strategy has one colour in all figures);
    /// other names follow in order of appearance.
    pub color_order: Vec<String>,
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];
const GRID: RGBColor = RGBColor(230, 230, 230);
const LEGEND_ROW: u32 = 24;
const ROW_PX: u32 = 22;

fn font_ready() -> Result<(), PlotError> {
    static R: OnceLock<Result<(), String>> = OnceLock::new();
    R.get_or_init(|| {
        register_font(FAMILY, FontStyle::Normal, FONT).map_err(|_| "not a TrueType font".into())
    })
    .clone()
    .map_err(PlotError::Font)
}

/// A tick label: at most 4 decimals, trailing zeros dropped ("20", "0.25").
fn tick_label(v: f64) -> String {
    if v != 0.0 && v.abs() < 1e-3 {
        return format!("{v:.1e}");
    }
    let t = format!("{v:.4}");
    let t = t.trim_end_matches('0').trim_end_matches('.');
    if t == "-0" {
        "0".into()
    } else {
        t.into()
    }
}

fn draw_err<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// Data bounds `(x0, x1, y0, y1)` of a panel.
fn bounds(p: &Panel) -> Result<(f64, f64, f64, f64), PlotError> {
    let empty = || PlotError::EmptyPanel {
        title: p.title.clone(),
    };
    let minmax = |it: &mut dyn Iterator<Item = f64>| {
        it.filter(|v| v.is_finite())
            .fold(None, |acc: Option<(f64, f64)>, v| match acc {
                None => Some((v, v)),
                Some((a, b)) => Some((a.min(v), b.max(v))),
            })
    };
    let (x0, x1, y0, y1) = match &p.content {
        Content::Series(series) => {
            for s in series {
                if let Style::Bars { width } = s.style {
                    if !(width.is_finite() && width > 0.0) {
                        return Err(PlotError::BinWidth {
                            title: p.title.clone(),
                            width,
                        });
                    }
                }
            }
            let pts: Vec<(f64, f64)> = series
                .iter()
                .flat_map(|s| s.points.iter().copied())
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect();
            let (mut x0, mut x1) = minmax(&mut pts.iter().map(|p| p.0)).ok_or_else(empty)?;
            let (mut y0, mut y1) = minmax(&mut pts.iter().map(|p| p.1)).ok_or_else(empty)?;
            for s in series {
                if let Style::Bars { width } = s.style {
                    x0 -= width / 2.0;
                    x1 += width / 2.0;
                    y0 = y0.min(0.0);
                    y1 = y1.max(0.0);
                }
                for (l, h) in &s.band {
                    for v in [l, h].into_iter().filter(|v| v.is_finite()) {
                        y0 = y0.min(*v);
                        y1 = y1.max(*v);
                    }
                }
            }
            (x0, x1, y0, y1)
        }
        Content::Bars { labels, values } => {
            if labels.len() != values.len() {
                return Err(PlotError::LabelCount {
                    title: p.title.clone(),
                    labels: labels.len(),
                    values: values.len(),
                });
            }
            let (a, b) = minmax(&mut values.iter().copied()).ok_or_else(empty)?;
            (a.min(0.0), b.max(0.0), 0.0, 0.0)
        }
        Content::Intervals(rows) => {
            let (a, b) = minmax(&mut rows.iter().flat_map(|r| [r.low, r.high, r.point]))
                .ok_or_else(empty)?;
            (a, b, 0.0, 0.0)
        }
    };
    let pad = |a: f64, b: f64| {
        let d = if b > a {
            (b - a) * 0.05
        } else {
            a.abs().max(1.0) * 0.05
        };
        (a - d, b + d)
    };
    let (x0, x1) = if matches!(p.content, Content::Series(_)) && x1 > x0 {
        (x0, x1)
    } else {
        pad(x0, x1)
    };
    let (y0, y1) = p.y_range.unwrap_or_else(|| pad(y0, y1));
    Ok((x0, x1, y0, y1))
}

impl Figure {
    /// An empty figure with a title and 480 x 360 panels.
    pub fn new(title: &str) -> Figure {
        Figure {
            title: (!title.is_empty()).then(|| title.into()),
            panels: Vec::new(),
            columns: 0,
            panel_width: 480,
            panel_height: 360,
            color_order: Vec::new(),
        }
    }

    /// Adds a panel.
    pub fn with_panel(mut self, panel: Panel) -> Figure {
        self.panels.push(panel);
        self
    }

    fn grid(&self) -> (usize, usize) {
        let cols = if self.columns == 0 {
            self.panels.len()
        } else {
            self.columns.min(self.panels.len())
        };
        (cols, self.panels.len().div_ceil(cols.max(1)))
    }

    fn cell_height(&self) -> u32 {
        let rows = self.panels.iter().map(Panel::rows).max().unwrap_or(0) as u32;
        self.panel_height.max(110 + ROW_PX * rows)
    }

    /// The names that get colours, in order of first appearance: series
    /// names, bar panels' colour keys, interval rows.
    fn color_names(&self) -> Vec<String> {
        let mut names: Vec<String> = self.color_order.clone();
        let mut add = |n: &str| {
            if !n.is_empty() && !names.iter().any(|x| x == n) {
                names.push(n.to_string());
            }
        };
        for p in &self.panels {
            match &p.content {
                Content::Series(s) => s.iter().for_each(|s| add(&s.name)),
                Content::Bars { .. } => add(p.color_key.as_deref().unwrap_or("")),
                Content::Intervals(r) => r.iter().for_each(|r| add(&r.label)),
            }
        }
        names
    }

    /// The legend's entries: named series (interval rows and bar panels are
    /// labelled on their axis).
    fn legend(&self) -> Vec<(String, bool)> {
        let mut out: Vec<(String, bool)> = Vec::new();
        for p in &self.panels {
            if let Content::Series(s) = &p.content {
                for s in s.iter().filter(|s| !s.name.is_empty()) {
                    if !out.iter().any(|(n, _)| *n == s.name) {
                        out.push((s.name.clone(), matches!(s.style, Style::Bars { .. })));
                    }
                }
            }
        }
        out
    }

    fn legend_rows(&self, width: u32) -> Vec<Vec<(String, bool)>> {
        let mut rows: Vec<Vec<(String, bool)>> = Vec::new();
        let mut used = 0u32;
        for e in self.legend() {
            let w = 40 + 8 * e.0.chars().count() as u32;
            match rows.last_mut() {
                Some(r) if used + w <= width.saturating_sub(20) => {
                    r.push(e);
                    used += w;
                }
                _ => {
                    rows.push(vec![e]);
                    used = w;
                }
            }
        }
        rows
    }

    /// Size of the whole figure in pixels.
    pub fn size(&self) -> (u32, u32) {
        let (cols, rows) = self.grid();
        let w = self.panel_width * cols as u32;
        let top = if self.title.is_some() { TITLE_BAND } else { 0 };
        let legend = self.legend_rows(w).len() as u32;
        let legend_h = if legend > 0 {
            8 + LEGEND_ROW * legend
        } else {
            0
        };
        (w, top + self.cell_height() * rows as u32 + legend_h)
    }

    fn color(&self, names: &[String], name: &str) -> RGBColor {
        names
            .iter()
            .position(|n| n == name)
            .map_or(PALETTE[0], |i| PALETTE[i % PALETTE.len()])
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        if self.panels.is_empty() {
            return Err(PlotError::NoPanels);
        }
        for p in &self.panels {
            bounds(p)?;
        }
        font_ready()?;
        root.fill(&WHITE).map_err(draw_err)?;
        let (w, _) = self.size();
        let (cols, rows) = self.grid();
        let mut y = 0i32;
        if let Some(t) = &self.title {
            let size = if t.chars().count() as u32 * 11 + 20 <= w {
                20
            } else {
                15
            };
            root.draw(&Text::new(
                t.clone(),
                (w as i32 / 2, TITLE_BAND as i32 / 2),
                (FAMILY, size)
                    .into_font()
                    .color(&BLACK)
                    .pos(Pos::new(HPos::Center, VPos::Center)),
            ))
            .map_err(draw_err)?;
            y = TITLE_BAND as i32;
        }
        let names = self.color_names();
        let ch = self.cell_height() as i32;
        for (i, p) in self.panels.iter().enumerate() {
            let (c, r) = ((i % cols) as i32, (i / cols) as i32);
            let x0 = c * self.panel_width as i32;
            let y0 = y + r * ch;
            let area = root.clone().shrink((x0, y0), (self.panel_width, ch as u32));
            self.draw_panel(root, &area, p, &names)?;
        }
        let ly = y + rows as i32 * ch + 8;
        for (r, entries) in self.legend_rows(w).iter().enumerate() {
            let total: i32 = entries
                .iter()
                .map(|e| 40 + 8 * e.0.chars().count() as i32)
                .sum();
            let mut x = (w as i32 - total).max(0) / 2;
            let yy = ly + r as i32 * LEGEND_ROW as i32 + LEGEND_ROW as i32 / 2;
            for (name, bars) in entries {
                let col = self.color(&names, name);
                if *bars {
                    root.draw(&Rectangle::new(
                        [(x, yy - 6), (x + 22, yy + 6)],
                        col.mix(0.5).filled(),
                    ))
                    .map_err(draw_err)?;
                } else {
                    root.draw(&PathElement::new(
                        vec![(x, yy), (x + 22, yy)],
                        col.stroke_width(3),
                    ))
                    .map_err(draw_err)?;
                }
                root.draw(&Text::new(
                    name.clone(),
                    (x + 28, yy),
                    (FAMILY, 14)
                        .into_font()
                        .color(&BLACK)
                        .pos(Pos::new(HPos::Left, VPos::Center)),
                ))
                .map_err(draw_err)?;
                x += 40 + 8 * name.chars().count() as i32;
            }
        }
        root.present().map_err(draw_err)?;
        Ok(())
    }

    fn draw_panel<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        area: &DrawingArea<DB, Shift>,
        p: &Panel,
        names: &[String],
    ) -> Result<(), PlotError> {
        let (x0, x1, y0, y1) = bounds(p)?;
        let labels = p.row_labels();
        let n = labels.len();
        let label_px = labels
            .iter()
            .map(|l| 7 * l.chars().count() as u32 + 14)
            .max()
            .unwrap_or(0);
        let y_area = if n > 0 { label_px.max(30) } else { 62 };
        let (ya, yb) = if n > 0 {
            (-0.5, n as f64 - 0.5)
        } else {
            (y0, y1)
        };
        let title_size = if p.title.chars().count() as u32 * 9 + 20 <= self.panel_width {
            16
        } else {
            13
        };
        let mut chart = ChartBuilder::on(area)
            .caption(p.title.clone(), (FAMILY, title_size))
            .margin(10)
            .margin_right(26)
            .x_label_area_size(44)
            .y_label_area_size(y_area)
            .build_cartesian_2d(x0..x1, ya..yb)
            .map_err(draw_err)?;
        let tick = (FAMILY, 12).into_font();
        let desc = (FAMILY, 14).into_font();
        let mut mesh = chart.configure_mesh();
        mesh.light_line_style(TRANSPARENT)
            .bold_line_style(GRID)
            .label_style(tick.clone())
            .axis_desc_style(desc)
            .x_labels(6)
            .x_label_formatter(&|v| tick_label(*v))
            .y_label_formatter(&|v| tick_label(*v))
            .x_desc(p.x_label.clone());
        if n > 0 {
            mesh.y_labels(0).disable_y_mesh();
        } else {
            mesh.y_labels(6).y_desc(p.y_label.clone());
        }
        mesh.draw().map_err(draw_err)?;

        // row y for row i (top to bottom)
        let row_y = |i: usize| (n - 1 - i) as f64;
        match &p.content {
            Content::Series(series) => {
                for s in series {
                    let col = self.color(names, &s.name);
                    if !s.band.is_empty() {
                        let pts: Vec<(f64, f64)> = s
                            .points
                            .iter()
                            .zip(&s.band)
                            .filter(|((x, _), (l, h))| {
                                x.is_finite() && l.is_finite() && h.is_finite()
                            })
                            .map(|((x, _), (_, h))| (*x, *h))
                            .chain(
                                s.points
                                    .iter()
                                    .zip(&s.band)
                                    .rev()
                                    .filter(|((x, _), (l, h))| {
                                        x.is_finite() && l.is_finite() && h.is_finite()
                                    })
                                    .map(|((x, _), (l, _))| (*x, *l)),
                            )
                            .collect();
                        if pts.len() >= 3 {
                            chart
                                .draw_series(std::iter::once(Polygon::new(
                                    pts,
                                    col.mix(0.2).filled(),
                                )))
                                .map_err(draw_err)?;
                        }
                    }
                    match s.style {
                        Style::Line => {
                            for run in s
                                .points
                                .split(|(x, y)| !(x.is_finite() && y.is_finite()))
                                .filter(|r| !r.is_empty())
                            {
                                if run.len() == 1 {
                                    chart
                                        .draw_series(std::iter::once(Circle::new(
                                            run[0],
                                            3,
                                            col.filled(),
                                        )))
                                        .map_err(draw_err)?;
                                } else {
                                    chart
                                        .draw_series(LineSeries::new(
                                            run.iter().copied(),
                                            col.stroke_width(2),
                                        ))
                                        .map_err(draw_err)?;
                                }
                            }
                        }
                        Style::Bars { width } => {
                            let fill = col.mix(if s.name.is_empty() { 1.0 } else { 0.45 });
                            chart
                                .draw_series(
                                    s.points
                                        .iter()
                                        .filter(|(x, y)| x.is_finite() && y.is_finite())
                                        .map(|&(x, y)| {
                                            Rectangle::new(
                                                [(x - width / 2.0, 0.0), (x + width / 2.0, y)],
                                                fill.filled(),
                                            )
                                        }),
                                )
                                .map_err(draw_err)?;
                        }
                    }
                }
            }
            Content::Bars { values, .. } => {
                let col = self.color(names, p.color_key.as_deref().unwrap_or(""));
                chart
                    .draw_series(
                        values
                            .iter()
                            .enumerate()
                            .filter(|(_, v)| v.is_finite())
                            .map(|(i, &v)| {
                                let y = row_y(i);
                                Rectangle::new([(0.0, y - 0.35), (v, y + 0.35)], col.filled())
                            }),
                    )
                    .map_err(draw_err)?;
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(0.0, ya), (0.0, yb)],
                        BLACK.stroke_width(1),
                    )))
                    .map_err(draw_err)?;
            }
            Content::Intervals(rows) => {
                for (i, r) in rows.iter().enumerate() {
                    let col = self.color(names, &r.label);
                    let y = row_y(i);
                    if r.low.is_finite() && r.high.is_finite() {
                        chart
                            .draw_series(std::iter::once(Rectangle::new(
                                [(r.low, y - 0.3), (r.high, y + 0.3)],
                                col.mix(0.75).filled(),
                            )))
                            .map_err(draw_err)?;
                    }
                    if r.point.is_finite() {
                        chart
                            .draw_series(std::iter::once(PathElement::new(
                                vec![(r.point, y - 0.3), (r.point, y + 0.3)],
                                BLACK.stroke_width(3),
                            )))
                            .map_err(draw_err)?;
                    }
                }
            }
        }
        // row labels left of the plotting area, in the label area
        for (i, l) in labels.iter().enumerate() {
            let (px, py) = chart.backend_coord(&(x0, row_y(i)));
            root.draw(&Text::new(
                l.to_string(),
                (px - 6, py),
                tick.clone()
                    .color(&BLACK)
                    .pos(Pos::new(HPos::Right, VPos::Center)),
            ))
            .map_err(draw_err)?;
        }
        Ok(())
    }

    /// Draws the figure into an RGB image.
    pub fn render(&self) -> Result<RgbImage, PlotError> {
        if self.panels.is_empty() {
            return Err(PlotError::NoPanels);
        }
        let (w, h) = self.size();
        let mut buf = vec![0u8; w as usize * h as usize * 3];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            self.draw(&root)?;
        }
        RgbImage::from_raw(w, h, buf).ok_or_else(|| PlotError::Draw("image buffer size".into()))
    }

    /// Draws the figure as SVG text.
    pub fn render_svg(&self) -> Result<String, PlotError> {
        if self.panels.is_empty() {
            return Err(PlotError::NoPanels);
        }
        let mut s = String::new();
        {
            let root = SVGBackend::with_string(&mut s, self.size()).into_drawing_area();
            self.draw(&root)?;
        }
        Ok(s)
    }

    /// The numbers behind the figure, one CSV line per drawn value:
    /// `panel,series,x,label,y,low,high` (series: a series' name, or the
    /// row label of bars and intervals; x: the point's x, or the row index;
    /// low / high: a band's or an interval's ends, empty where none).
    pub fn to_csv(&self) -> String {
        let mut o = String::from("panel,series,x,label,y,low,high\n");
        let q = |s: &str| {
            if s.contains([',', '"', '\n']) {
                format!("\"{}\"", s.replace('"', "\"\""))
            } else {
                s.to_string()
            }
        };
        let f = |v: f64| {
            if v.is_finite() {
                format!("{v}")
            } else {
                String::new()
            }
        };
        for p in &self.panels {
            match &p.content {
                Content::Series(series) => {
                    for s in series {
                        for (i, &(x, y)) in s.points.iter().enumerate() {
                            let (l, h) = s.band.get(i).copied().unwrap_or((f64::NAN, f64::NAN));
                            let _ = writeln!(
                                o,
                                "{},{},{},,{},{},{}",
                                q(&p.title),
                                q(&s.name),
                                f(x),
                                f(y),
                                f(l),
                                f(h)
                            );
                        }
                    }
                }
                Content::Bars { labels, values } => {
                    for (i, (l, v)) in labels.iter().zip(values).enumerate() {
                        let _ = writeln!(
                            o,
                            "{},{},{i},{},{},,",
                            q(&p.title),
                            q(p.color_key.as_deref().unwrap_or("")),
                            q(l),
                            f(*v)
                        );
                    }
                }
                Content::Intervals(rows) => {
                    for (i, r) in rows.iter().enumerate() {
                        let _ = writeln!(
                            o,
                            "{},{},{i},{},{},{},{}",
                            q(&p.title),
                            q(&r.label),
                            q(&r.label),
                            f(r.point),
                            f(r.low),
                            f(r.high)
                        );
                    }
                }
            }
        }
        o
    }

    /// Writes the figure as `path` (PNG), with the SVG and the CSV of its
    /// numbers beside it (`path` with the extensions `svg` and `csv`);
    /// returns the three files.
    pub fn save(&self, path: &Path) -> Result<Vec<PathBuf>, PlotError> {
        let img = self.render()?;
        img.save_with_format(path, image::ImageFormat::Png)
            .map_err(|source| PlotError::Write {
                path: path.into(),
                source,
            })?;
        let svg = path.with_extension("svg");
        let csv = path.with_extension("csv");
        for (p, text) in [(&svg, self.render_svg()?), (&csv, self.to_csv())] {
            std::fs::write(p, text).map_err(|source| PlotError::Io {
                path: p.clone(),
                source,
            })?;
        }
        Ok(vec![path.to_path_buf(), svg, csv])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn coloured(img: &RgbImage, x: u32, y0: u32, y1: u32) -> usize {
        (y0..y1)
            .filter(|&y| {
                let c = img.get_pixel(x, y).0;
                c[0] != c[1] || c[1] != c[2]
            })
            .count()
    }

    #[test]
    fn bars_draw_where_the_values_are() {
        let fig = Figure {
            title: None,
            columns: 0,
            panel_width: 300,
            panel_height: 200,
            color_order: Vec::new(),
            panels: vec![Panel::lines(
                "",
                "",
                "",
                vec![Series::new("", vec![(0.0, 0.0), (1.0, 4.0)]).as_bars(0.8)],
            )],
        };
        let img = fig.render().unwrap();
        assert_eq!((img.width(), img.height()), (300, 200));
        // the tall bar (x 1) is right of the middle, the zero bar left of it
        let left: usize = (60..150).map(|x| coloured(&img, x, 0, 200)).sum();
        let right: usize = (160..290).map(|x| coloured(&img, x, 0, 200)).sum();
        assert!(left < 300, "a zero bar is (almost) flat: {left}");
        assert!(right > 3000, "the tall bar is tall: {right}");
    }

    #[test]
    fn legend_below_the_panels_and_text_anti_aliased() {
        let fig = Figure::new("title").with_panel(Panel::lines(
            "p",
            "x",
            "y",
            vec![
                Series::new("alpha", vec![(0.0, 0.0), (1.0, 1.0)]),
                Series::new("beta", vec![(0.0, 1.0), (1.0, 0.0)]),
            ],
        ));
        let (w, h) = fig.size();
        assert_eq!((w, h), (480, TITLE_BAND + 360 + 8 + LEGEND_ROW));
        let img = fig.render().unwrap();
        // the legend band holds both colours' swatches, below the panel
        let band = TITLE_BAND + 360..h;
        let has = |c: RGBColor| {
            band.clone()
                .any(|y| (0..w).any(|x| img.get_pixel(x, y).0 == [c.0, c.1, c.2]))
        };
        assert!(has(PALETTE[0]) && has(PALETTE[1]));
        // anti-aliased glyphs: grey levels between black and white in the title
        let greys = (0..TITLE_BAND)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                let c = img.get_pixel(x, y).0;
                c[0] == c[1] && c[1] == c[2] && c[0] > 20 && c[0] < 235
            })
            .count();
        assert!(greys > 20, "{greys} grey pixels in the title");
        let svg = fig.render_svg().unwrap();
        assert!(svg.contains("<svg") && svg.contains("alpha"));
    }

    #[test]
    fn csv_holds_every_value() {
        let fig = Figure::new("f")
            .with_panel(Panel::intervals(
                "IQM",
                "HNS",
                vec![Interval {
                    label: "mtro, 2".into(),
                    point: 1.5,
                    low: 1.0,
                    high: 2.0,
                }],
            ))
            .with_panel(Panel::lines(
                "profile",
                "tau",
                "fraction",
                vec![Series::new("s", vec![(0.0, 1.0)]).with_band(vec![(0.9, 1.0)])],
            ));
        assert_eq!(
            fig.to_csv(),
            "panel,series,x,label,y,low,high\nIQM,\"mtro, 2\",0,\"mtro, 2\",1.5,1,2\n\
             profile,s,0,,1,0.9,1\n"
        );
    }

    #[test]
    fn tick_labels() {
        assert_eq!(tick_label(20.0), "20");
        assert_eq!(tick_label(-20.0), "-20");
        assert_eq!(tick_label(0.25), "0.25");
        assert_eq!(tick_label(-0.00001), "-1.0e-5");
        assert_eq!(tick_label(0.0), "0");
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
