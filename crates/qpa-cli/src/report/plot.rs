//! Figures of `qpa report` as PNG, drawn with plotters' bitmap backend: mean lines with a shaded 95% band
//! and dashed vertical markers, in the seed paper's colours (SAC green, PEBBLE blue, SURF brown, QPA red).
//! Text uses the DejaVu Sans file shipped in `crates/qpa-cli/assets/` (ab_glyph), so no system font lookup
//! happens and a bare machine draws the same pixels.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{Result, anyhow};
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

/// Figure size in pixels.
pub const SIZE: (u32, u32) = (960, 640);

static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// One x of a curve: the mean over seeds and its 95% band (`lo == hi == mean` with one seed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    pub x: f64,
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
}

pub struct Curve {
    pub label: String,
    pub color: RGBColor,
    pub points: Vec<Point>,
}

pub struct Figure {
    pub title: String,
    pub x_desc: String,
    pub y_desc: String,
    pub curves: Vec<Curve>,
    /// x positions of black dashed vertical lines (the last feedback step).
    pub vlines: Vec<f64>,
    /// Legend entry of the dashed lines.
    pub vline_label: String,
}

const SAC: RGBColor = RGBColor(44, 160, 44);
const QPA: RGBColor = RGBColor(214, 39, 40);
const SURF: RGBColor = RGBColor(140, 86, 75);
const PEBBLE: RGBColor = RGBColor(31, 119, 180);
/// Matplotlib's tab10 less the four above: for further query schemes and settings.
const OTHERS: [RGBColor; 6] = [
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The colour of a method in the seed's figures; other PEBBLE query schemes and unknown methods take the
/// remaining tab10 colours by `index`.
pub fn color_for(method: &str, query: &str, index: usize) -> RGBColor {
    match (method, query) {
        ("sac", _) => SAC,
        ("qpa", _) => QPA,
        ("surf", _) => SURF,
        ("pebble", "disagreement") => PEBBLE,
        ("pebble", "uniform") => OTHERS[0],
        _ => OTHERS[(index + 1) % OTHERS.len()],
    }
}

fn fonts() -> Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| register_font("sans-serif", FontStyle::Normal, FONT).is_ok());
    if ok { Ok(()) } else { Err(anyhow!("the bundled DejaVuSans.ttf is not a usable font")) }
}

/// `1000` → `1k`, `1500000` → `1.5M`.
pub fn steps_label(x: f64) -> String {
    let (v, unit) = match x.abs() {
        a if a >= 1e6 => (x / 1e6, "M"),
        a if a >= 1e3 => (x / 1e3, "k"),
        _ => (x, ""),
    };
    let s = format!("{v:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    format!("{s}{unit}")
}

/// `y` with the decimals a tick spacing of `spacing` needs (trailing zeros dropped); never `-0`.
pub fn number_label(y: f64, spacing: f64) -> String {
    let decimals = (1.0 - spacing.abs().max(1e-9).log10().floor()).clamp(0.0, 9.0) as usize;
    let s = format!("{y:.decimals$}");
    let s = if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.') } else { &s };
    if s == "-0" { "0".to_string() } else { s.to_string() }
}

fn y_range(fig: &Figure) -> (f64, f64) {
    let ys = fig.curves.iter().flat_map(|c| c.points.iter().flat_map(|p| [p.lo, p.hi, p.mean]));
    let (lo, hi) = ys.filter(|y| y.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| (a.min(y), b.max(y)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = if hi > lo { 0.05 * (hi - lo) } else { 1.0 };
    (lo - pad, hi + pad)
}

/// Draw `fig` into a PNG at `path`.
pub fn draw(fig: &Figure, path: &Path) -> Result<()> {
    fonts()?;
    let err = |e: &dyn std::fmt::Display| anyhow!("drawing {}: {e}", path.display());
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let x_max = fig.curves.iter().flat_map(|c| c.points.iter().map(|p| p.x)).chain(fig.vlines.iter().copied()).fold(1.0, f64::max);
    let (y0, y1) = y_range(fig);
    let (y1, legend_at) = legend_layout(fig, x_max * 1.02, (y0, y1));
    let legend_font = legend_font_px(fig);
    let mut chart = ChartBuilder::on(&root)
        .caption(&fig.title, ("sans-serif", 28))
        .margin(20)
        .x_label_area_size(60)
        .y_label_area_size(90)
        .build_cartesian_2d(0.0..x_max * 1.02, y0..y1)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .bold_line_style(BLACK.mix(0.08))
        .light_line_style(TRANSPARENT)
        .x_desc(&fig.x_desc)
        .y_desc(&fig.y_desc)
        .label_style(("sans-serif", 18))
        .axis_desc_style(("sans-serif", 22))
        .x_labels(6)
        .y_labels(6)
        .x_label_formatter(&|x| steps_label(*x))
        .y_label_formatter(&|y| number_label(*y, (y1 - y0) / 6.0))
        .draw()
        .map_err(|e| err(&e))?;
    // Two curves of one method (settings differ) must not share a colour.
    let mut colors: Vec<RGBColor> = Vec::new();
    for c in &fig.curves {
        let mut color = c.color;
        let mut k = 0;
        while colors.contains(&color) && k < OTHERS.len() {
            color = OTHERS[k];
            k += 1;
        }
        colors.push(color);
    }
    // Every band first, so no band tints another method's line.
    for (c, &color) in fig.curves.iter().zip(&colors) {
        let band: Vec<(f64, f64)> = c.points.iter().map(|p| (p.x, p.hi)).chain(c.points.iter().rev().map(|p| (p.x, p.lo))).collect();
        chart.draw_series(std::iter::once(Polygon::new(band, color.mix(0.2).filled()))).map_err(|e| err(&e))?;
    }
    for (c, &color) in fig.curves.iter().zip(&colors) {
        chart
            .draw_series(LineSeries::new(c.points.iter().map(|p| (p.x, p.mean)), color.stroke_width(3)))
            .map_err(|e| err(&e))?
            .label(&c.label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3)));
        // a method evaluated once so far has no line and no band to see: a marker and its interval
        if let [p] = c.points.as_slice() {
            chart
                .draw_series(std::iter::once(PathElement::new(vec![(p.x, p.lo), (p.x, p.hi)], color.stroke_width(2))))
                .map_err(|e| err(&e))?;
            chart.draw_series(std::iter::once(Circle::new((p.x, p.mean), 5, color.filled()))).map_err(|e| err(&e))?;
        }
    }
    for (i, &x) in fig.vlines.iter().enumerate() {
        let s = chart.draw_series(DashedLineSeries::new(vec![(x, y0), (x, y1)], 10, 7, BLACK.stroke_width(2))).map_err(|e| err(&e))?;
        if i == 0 && !fig.vline_label.is_empty() {
            s.label(&fig.vline_label).legend(|(x, y)| {
                EmptyElement::at((x, y))
                    + PathElement::new(vec![(0, 0), (9, 0)], BLACK.stroke_width(2))
                    + PathElement::new(vec![(15, 0), (24, 0)], BLACK.stroke_width(2))
            });
        }
    }
    chart
        .configure_series_labels()
        .position(legend_at)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.3))
        .label_font(("sans-serif", legend_font))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// The legend's font size: 18 px, or smaller (down to 10) where the longest label would not fit the plotting
/// area's width at 18 (a sweep's labels name every setting that differs: their line samples, drawn left
/// of the text, fell off the plot's left edge).
fn legend_font_px(fig: &Figure) -> u32 {
    let area_w = (SIZE.0 - 2 * 20 - 90) as f64;
    // ~10 px a character at 18 px, and 64 px for the sample and margins
    let width_at_18 = 64.0 + 10.0 * legend_longest(fig) as f64;
    if width_at_18 <= area_w { 18 } else { ((18.0 * (area_w - 64.0) / (width_at_18 - 64.0)).floor() as u32).clamp(10, 18) }
}

fn legend_longest(fig: &Figure) -> usize {
    fig.curves.iter().map(|c| c.label.chars().count()).chain([fig.vline_label.chars().count()]).max().unwrap_or(0)
}

/// Where the legend goes, and the top of the y range that leaves room for it: the emptiest corner (see
/// [`legend_corner`]); where every corner has something drawn in it, the y range grows upwards by the
/// legend's height and the legend sits in the room made above the curves.
fn legend_layout(fig: &Figure, x_max: f64, (y0, y1): (f64, f64)) -> (f64, SeriesLabelPosition) {
    let entries = fig.curves.len() + usize::from(!fig.vlines.is_empty() && !fig.vline_label.is_empty());
    let longest = legend_longest(fig);
    // the plotting area of `draw`'s layout (SIZE less margins, axis labels and caption), and plotters'
    // legend at 18 px: ~10 px a character, a 24 px sample and margins across, ~24 px an entry down (all
    // scaled with a smaller font)
    let (area_w, area_h) = ((SIZE.0 - 2 * 20 - 90) as f64, (SIZE.1 - 2 * 20 - 60 - 40) as f64);
    let f = legend_font_px(fig) as f64 / 18.0;
    let size = (((64.0 + 10.0 * f * longest as f64) / area_w).min(1.0), ((12.0 + 24.0 * f * entries as f64) / area_h).min(0.9));
    let (covered, at) = legend_corner(fig, (0.0, x_max), (y0, y1), size);
    if covered == 0 {
        return (y1, at);
    }
    (y0 + (y1 - y0) / (1.0 - size.1), SeriesLabelPosition::UpperRight)
}

/// The corner of the plot whose legend box (`size`: width and height as fractions of the plotting area)
/// covers the fewest drawn points, and how many: each curve's means and band edges, and its lines sampled
/// between evaluations (not the dashed vertical lines: they span every height). Ties go in the order lower
/// right, upper right, upper left, lower left.
fn legend_corner(fig: &Figure, xs: (f64, f64), ys: (f64, f64), size: (f64, f64)) -> (usize, SeriesLabelPosition) {
    let (w, h) = (size.0.clamp(0.0, 1.0), size.1.clamp(0.0, 1.0));
    let to_unit = |x: f64, y: f64| ((x - xs.0) / (xs.1 - xs.0).max(1e-12), (y - ys.0) / (ys.1 - ys.0).max(1e-12));
    let mut drawn: Vec<(f64, f64)> = Vec::new();
    for c in &fig.curves {
        for pair in c.points.windows(2) {
            for k in 0..16 {
                let t = k as f64 / 16.0;
                let lerp = |a: f64, b: f64| a + (b - a) * t;
                let x = lerp(pair[0].x, pair[1].x);
                for (a, b) in [(pair[0].mean, pair[1].mean), (pair[0].lo, pair[1].lo), (pair[0].hi, pair[1].hi)] {
                    drawn.push(to_unit(x, lerp(a, b)));
                }
            }
        }
        for p in &c.points {
            drawn.extend([to_unit(p.x, p.mean), to_unit(p.x, p.lo), to_unit(p.x, p.hi)]);
        }
    }
    // (position, x range, y range) in unit coordinates, y up
    let corners = [
        (SeriesLabelPosition::LowerRight, (1.0 - w, 1.0), (0.0, h)),
        (SeriesLabelPosition::UpperRight, (1.0 - w, 1.0), (1.0 - h, 1.0)),
        (SeriesLabelPosition::UpperLeft, (0.0, w), (1.0 - h, 1.0)),
        (SeriesLabelPosition::LowerLeft, (0.0, w), (0.0, h)),
    ];
    let covered = |(x0, x1): (f64, f64), (y0, y1): (f64, f64)| {
        drawn.iter().filter(|(x, y)| y.is_finite() && (x0..=x1).contains(x) && (y0..=y1).contains(y)).count()
    };
    let mut best = (usize::MAX, SeriesLabelPosition::LowerRight);
    for (pos, xr, yr) in corners {
        let n = covered(xr, yr);
        if n < best.0 {
            best = (n, pos);
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figure(curves: Vec<Vec<(f64, f64)>>) -> Figure {
        Figure {
            title: String::new(),
            x_desc: String::new(),
            y_desc: String::new(),
            curves: curves
                .into_iter()
                .map(|pts| Curve {
                    label: "m".into(),
                    color: QPA,
                    points: pts.into_iter().map(|(x, y)| Point { x, mean: y, lo: y - 1.0, hi: y + 1.0 }).collect(),
                })
                .collect(),
            vlines: vec![],
            vline_label: String::new(),
        }
    }

    fn corner_name(p: SeriesLabelPosition) -> &'static str {
        match p {
            SeriesLabelPosition::LowerRight => "lower right",
            SeriesLabelPosition::UpperRight => "upper right",
            SeriesLabelPosition::UpperLeft => "upper left",
            SeriesLabelPosition::LowerLeft => "lower left",
            _ => "elsewhere",
        }
    }

    #[test]
    fn the_legend_goes_to_the_corner_the_curves_leave_empty() {
        let size = (0.3, 0.3);
        // a rising curve fills the lower left and the upper right: the legend goes lower right
        let rising = figure(vec![(0..=10).map(|i| (i as f64 * 10.0, i as f64 * 10.0)).collect()]);
        assert_eq!(corner_name(legend_corner(&rising, (0.0, 100.0), (0.0, 100.0), size).1), "lower right");
        // a low curve reaching the lower right, others up left (as PrefPPO's against the rest in
        // results/walker_walk-100-h100-2026-12-13-paper-schedule/latest/): the legend goes upper right
        let low_and_up_left = figure(vec![
            (1..=17).map(|i| (i as f64 * 10.0, 10.0 + i as f64 * 0.5)).collect(),
            vec![(10.0, 95.0), (20.0, 90.0), (30.0, 92.0)],
        ]);
        assert_eq!(corner_name(legend_corner(&low_and_up_left, (0.0, 175.0), (0.0, 100.0), size).1), "upper right");
        // curves along the top and the bottom of the right half: the legend goes to the left side's free corner
        let right = figure(vec![
            (5..=10).map(|i| (i as f64 * 10.0, 95.0)).collect(),
            (5..=10).map(|i| (i as f64 * 10.0, 5.0)).collect(),
            vec![(0.0, 5.0), (40.0, 5.0)],
        ]);
        assert_eq!(corner_name(legend_corner(&right, (0.0, 100.0), (0.0, 100.0), size).1), "upper left");
    }

    #[test]
    fn where_every_corner_is_drawn_on_the_y_range_grows_to_make_room_above_the_curves() {
        // a band over the whole plot: no corner is free
        let full: Vec<(f64, f64)> = (0..=10).map(|i| (i as f64 * 10.0, 50.0)).collect();
        let mut fig = figure(vec![full]);
        fig.curves[0].points.iter_mut().for_each(|p| (p.lo, p.hi) = (0.0, 100.0));
        let (top, at) = legend_layout(&fig, 100.0, (0.0, 100.0));
        assert_eq!(corner_name(at), "upper right");
        // the legend's box, measured from the new top, ends above every drawn point
        let h = (12.0 + 24.0) / (SIZE.1 - 2 * 20 - 60 - 40) as f64; // one entry's legend, as a fraction
        assert!(top > 100.0 && top - top * h >= 100.0 - 1e-9, "top {top}");
        // nothing moves where a corner is free
        let rising = figure(vec![(0..=10).map(|i| (i as f64 * 10.0, i as f64 * 10.0)).collect()]);
        assert_eq!(legend_layout(&rising, 100.0, (0.0, 100.0)).0, 100.0);
    }

    #[test]
    fn a_legend_of_long_labels_shrinks_its_font_to_fit_the_plot() {
        let mut fig = figure(vec![vec![(0.0, 0.0), (100.0, 100.0)]]);
        fig.curves[0].label = "PEBBLE (uniform)".into();
        assert_eq!(legend_font_px(&fig), 18);
        // a sweep's label naming four settings: 101 characters, ~1,074 px at 18 px against an 830 px area
        fig.curves[0].label = "QPA qpa.policy_aligned_episodes=10 query.buffer_episodes=30 run.seed_steps=1000 run.total_steps=6500".into();
        let px = legend_font_px(&fig);
        assert!((10..18).contains(&px), "{px}");
        let area_w = (SIZE.0 - 2 * 20 - 90) as f64;
        assert!(64.0 + 10.0 * px as f64 / 18.0 * fig.curves[0].label.chars().count() as f64 <= area_w);
    }

    #[test]
    fn step_labels_use_k_and_m() {
        assert_eq!(steps_label(0.0), "0");
        assert_eq!(steps_label(500.0), "500");
        assert_eq!(steps_label(2500.0), "2.5k");
        assert_eq!(steps_label(1_000_000.0), "1M");
        assert_eq!(steps_label(250_000.0), "250k");
    }

    #[test]
    fn number_labels_follow_the_tick_spacing_and_drop_minus_zero() {
        // spacing 50 → no decimals; 2.3 → up to 1; 0.1 → up to 2, trailing zeros dropped
        assert_eq!(number_label(-120.4, 50.0), "-120");
        assert_eq!(number_label(-0.2, 50.0), "0");
        assert_eq!(number_label(-4.999999, 2.3), "-5");
        assert_eq!(number_label(2.5, 2.3), "2.5");
        assert_eq!(number_label(-0.04, 0.1), "-0.04");
    }
}
