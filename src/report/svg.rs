//! Plots as inline SVG, drawn by hand: line charts (training curves, the lens's focus), a top-down
//! scatter of cameras and sparse points, horizontal bars (stage times). No scripts, no fonts
//! beyond the browser's sans-serif, so the page renders the same offline.

use std::fmt::Write as _;

use super::html::escape;

/// One line of a chart: a name for the legend, a CSS colour, (x, y) points.
pub struct Series {
    pub name: String,
    pub color: &'static str,
    pub points: Vec<(f64, f64)>,
    /// A dot at every point (sparse measurements), not only the line through them.
    pub dots: bool,
    pub dashed: bool,
}

impl Series {
    /// A plain line.
    pub fn line(name: impl Into<String>, color: &'static str, points: Vec<(f64, f64)>) -> Self {
        Series { name: name.into(), color, points, dots: false, dashed: false }
    }
}

/// A vertical marker on a line chart (a phase change, a rollback), labelled at the top.
pub struct Marker {
    pub x: f64,
    pub label: String,
}

pub struct LineChart<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub log_y: bool,
    pub series: Vec<Series>,
    pub markers: Vec<Marker>,
}

const W: f64 = 560.0;
const H: f64 = 300.0;
const LEFT: f64 = 64.0;
const RIGHT: f64 = 16.0;
const TOP: f64 = 34.0;
const BOTTOM: f64 = 46.0;

/// Ticks at 1, 2 or 5 × 10^k covering [lo, hi], about `n` of them.
fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if !(hi > lo) {
        return vec![lo];
    }
    let raw = (hi - lo) / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    let step = mag * if f < 1.5 { 1.0 } else if f < 3.0 { 2.0 } else if f < 7.0 { 5.0 } else { 10.0 };
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + step * 1e-9 {
        out.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        t += step;
    }
    out
}

fn fmt_tick(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 {
        "0".into()
    } else if a >= 1e4 || a < 1e-2 {
        format!("{v:.0e}")
    } else if a >= 100.0 || v.fract() == 0.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

fn open(svg: &mut String, w: f64, h: f64, title: &str) {
    let _ = write!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="{w}" height="{h}" font-family="sans-serif" font-size="11"><rect width="{w}" height="{h}" fill="white"/><text x="{x}" y="18" text-anchor="middle" font-size="13" font-weight="bold">{t}</text>"#,
        x = w / 2.0,
        t = escape(title)
    );
}

impl LineChart<'_> {
    pub fn to_svg(&self) -> String {
        let ty = |y: f64| if self.log_y { y.max(f64::MIN_POSITIVE).log10() } else { y };
        let finite: Vec<(f64, f64)> = self.series.iter().flat_map(|s| s.points.iter().copied()).filter(|(x, y)| x.is_finite() && y.is_finite() && (!self.log_y || *y > 0.0)).collect();
        let mut svg = String::new();
        open(&mut svg, W, H, self.title);
        if finite.is_empty() {
            svg.push_str(r#"<text x="280" y="150" text-anchor="middle">no data</text></svg>"#);
            return svg;
        }
        let (mut x0, mut x1) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (x, _)| (a.min(*x), b.max(*x)));
        let (mut y0, mut y1) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (_, y)| (a.min(ty(*y)), b.max(ty(*y))));
        if x1 <= x0 {
            x0 -= 0.5;
            x1 += 0.5;
        }
        if y1 <= y0 {
            y0 -= 0.5;
            y1 += 0.5;
        }
        let pad = (y1 - y0) * 0.05;
        let (y0, y1) = (y0 - pad, y1 + pad);
        let (pw, ph) = (W - LEFT - RIGHT, H - TOP - BOTTOM);
        let px = |x: f64| LEFT + (x - x0) / (x1 - x0) * pw;
        let py = |y: f64| TOP + ph - (y - y0) / (y1 - y0) * ph;
        // Grid and ticks.
        for t in nice_ticks(x0, x1, 6) {
            let _ = write!(svg, r##"<line x1="{x:.1}" y1="{TOP}" x2="{x:.1}" y2="{b:.1}" stroke="#eee"/><text x="{x:.1}" y="{ty:.1}" text-anchor="middle">{l}</text>"##, x = px(t), b = TOP + ph, ty = TOP + ph + 14.0, l = fmt_tick(t));
        }
        let y_ticks: Vec<(f64, String)> = if self.log_y {
            let (lo, hi) = (y0.floor() as i32, y1.ceil() as i32);
            let decades: Vec<(f64, String)> = (lo..=hi).map(|k| (k as f64, fmt_tick(10f64.powi(k)))).filter(|(v, _)| *v >= y0 && *v <= y1).collect();
            if decades.len() >= 2 {
                decades
            } else {
                nice_ticks(10f64.powf(y0), 10f64.powf(y1), 4).into_iter().filter(|v| *v > 0.0).map(|v| (v.log10(), fmt_tick(v))).collect()
            }
        } else {
            nice_ticks(y0, y1, 5).into_iter().map(|v| (v, fmt_tick(v))).collect()
        };
        for (v, l) in y_ticks {
            let _ = write!(svg, r##"<line x1="{LEFT}" y1="{y:.1}" x2="{r:.1}" y2="{y:.1}" stroke="#eee"/><text x="{tx:.1}" y="{yy:.1}" text-anchor="end">{l}</text>"##, y = py(v), r = LEFT + pw, tx = LEFT - 4.0, yy = py(v) + 4.0);
        }
        let _ = write!(svg, r##"<rect x="{LEFT}" y="{TOP}" width="{pw}" height="{ph}" fill="none" stroke="#888"/>"##);
        let _ = write!(svg, r#"<text x="{x:.1}" y="{y:.1}" text-anchor="middle">{l}</text>"#, x = LEFT + pw / 2.0, y = H - 8.0, l = escape(self.x_label));
        let _ = write!(svg, r#"<text transform="translate(14 {y:.1}) rotate(-90)" text-anchor="middle">{l}</text>"#, y = TOP + ph / 2.0, l = escape(self.y_label));
        for m in &self.markers {
            if m.x < x0 || m.x > x1 {
                continue;
            }
            let _ = write!(svg, r##"<line x1="{x:.1}" y1="{TOP}" x2="{x:.1}" y2="{b:.1}" stroke="#c66" stroke-dasharray="4 3"/><text x="{tx:.1}" y="{ty:.1}" fill="#a33" font-size="10">{l}</text>"##, x = px(m.x), b = TOP + ph, tx = px(m.x) + 3.0, ty = TOP + 10.0, l = escape(&m.label));
        }
        for s in &self.series {
            let pts: Vec<String> = s.points.iter().filter(|(x, y)| x.is_finite() && y.is_finite() && (!self.log_y || *y > 0.0)).map(|(x, y)| format!("{:.1},{:.1}", px(*x), py(ty(*y)))).collect();
            if pts.len() > 1 {
                let dash = if s.dashed { r#" stroke-dasharray="5 3""# } else { "" };
                let _ = write!(svg, r#"<polyline fill="none" stroke="{}" stroke-width="1.5"{dash} points="{}"/>"#, s.color, pts.join(" "));
            }
            if pts.len() == 1 || s.dots {
                for p in &pts {
                    let _ = write!(svg, r#"<circle cx="{}" r="3" fill="{}"/>"#, p.replace(',', "\" cy=\""), s.color);
                }
            }
        }
        if self.series.len() > 1 {
            let longest = self.series.iter().map(|s| s.name.chars().count()).max().unwrap_or(0) as f64;
            for (i, s) in self.series.iter().enumerate() {
                let (lx, ly) = (LEFT + pw - 30.0 - 6.5 * longest.max(18.0), TOP + 14.0 + 14.0 * i as f64);
                let _ = write!(svg, r#"<line x1="{lx}" y1="{y}" x2="{x2}" y2="{y}" stroke="{c}" stroke-width="2"/><text x="{tx}" y="{ty}">{n}</text>"#, y = ly - 4.0, x2 = lx + 16.0, c = s.color, tx = lx + 20.0, ty = ly, n = escape(&s.name));
            }
        }
        svg.push_str("</svg>");
        svg
    }
}

/// SVG charts one above the other in one SVG (each keeps its own size).
pub fn stack(charts: &[String]) -> String {
    let mut out = format!(r#"<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {W} {h}" width="{W}" height="{h}">"#, h = H * charts.len() as f64);
    for (i, c) in charts.iter().enumerate() {
        let _ = write!(out, r#"<g transform="translate(0 {})">{c}</g>"#, H * i as f64);
    }
    out.push_str("</svg>");
    out
}

/// A camera seen from above: its centre and viewing direction in the plot's plane, and its time.
pub struct CameraMark {
    pub at: (f64, f64),
    pub dir: (f64, f64),
    pub time: f64,
}

/// Colour of `t` ∈ [0, 1] on a blue → orange ramp (camera time).
fn ramp(t: f64) -> String {
    let t = t.clamp(0.0, 1.0);
    let (r, g, b) = (30.0 + 225.0 * t, 90.0 + 60.0 * t, 200.0 - 170.0 * t);
    format!("rgb({:.0},{:.0},{:.0})", r, g, b)
}

/// The top-down plot: sparse points (their own colours), the camera path, each camera's
/// viewing direction. `points` are (x, y, rgb) in the same plane as the cameras.
pub fn top_down(title: &str, cameras: &[CameraMark], points: &[(f64, f64, [u8; 3])]) -> String {
    let (w, h) = (560.0, 420.0);
    let mut svg = String::new();
    open(&mut svg, w, h, title);
    // The view: every camera, and the points' central 96 % on each axis (outliers would shrink
    // everything else to a dot).
    let quantile = |mut v: Vec<f64>, q: f64| -> Option<f64> {
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(v[((v.len() - 1) as f64 * q).round() as usize])
    };
    let xs: Vec<f64> = points.iter().map(|p| p.0).collect();
    let ys: Vec<f64> = points.iter().map(|p| p.1).collect();
    let mut lo = (f64::INFINITY, f64::INFINITY);
    let mut hi = (f64::NEG_INFINITY, f64::NEG_INFINITY);
    for c in cameras {
        lo = (lo.0.min(c.at.0), lo.1.min(c.at.1));
        hi = (hi.0.max(c.at.0), hi.1.max(c.at.1));
    }
    if let (Some(a), Some(b), Some(c), Some(d)) = (quantile(xs.clone(), 0.02), quantile(xs, 0.98), quantile(ys.clone(), 0.02), quantile(ys, 0.98)) {
        lo = (lo.0.min(a), lo.1.min(c));
        hi = (hi.0.max(b), hi.1.max(d));
    }
    if !lo.0.is_finite() {
        svg.push_str(r#"<text x="280" y="210" text-anchor="middle">no cameras</text></svg>"#);
        return svg;
    }
    let span = (hi.0 - lo.0).max(hi.1 - lo.1).max(1e-9) * 1.1;
    let centre = ((lo.0 + hi.0) / 2.0, (lo.1 + hi.1) / 2.0);
    let (pw, ph) = (w - 40.0, h - TOP - 40.0);
    let scale = pw.min(ph) / span;
    let px = |p: (f64, f64)| (w / 2.0 + (p.0 - centre.0) * scale, TOP + ph / 2.0 - (p.1 - centre.1) * scale);
    let inside = |(x, y): (f64, f64)| x >= 20.0 && x <= w - 20.0 && y >= TOP && y <= TOP + ph;
    let _ = write!(svg, r##"<rect x="20" y="{TOP}" width="{pw}" height="{ph}" fill="#fafafa" stroke="#888"/>"##);
    for (x, y, c) in points {
        let q = px((*x, *y));
        if inside(q) {
            let _ = write!(svg, r#"<circle cx="{:.1}" cy="{:.1}" r="1.6" fill="rgb({},{},{})" fill-opacity="0.8"/>"#, q.0, q.1, c[0], c[1], c[2]);
        }
    }
    let path: Vec<String> = cameras.iter().map(|c| px(c.at)).map(|(x, y)| format!("{x:.1},{y:.1}")).collect();
    let _ = write!(svg, r##"<polyline fill="none" stroke="#444" stroke-width="1" points="{}"/>"##, path.join(" "));
    let arrow = span * 0.06;
    for c in cameras {
        let a = px(c.at);
        let b = px((c.at.0 + c.dir.0 * arrow, c.at.1 + c.dir.1 * arrow));
        let col = ramp(c.time);
        let _ = write!(svg, r#"<line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{col}" stroke-width="1.2"/><circle cx="{:.1}" cy="{:.1}" r="3" fill="{col}"/>"#, a.0, a.1, b.0, b.1, a.0, a.1);
    }
    let _ = write!(
        svg,
        r##"<text x="20" y="{y}" fill="#555">{n} cameras (blue → orange: time), {p} sparse points; x: the cameras' right, up: their viewing direction</text></svg>"##,
        y = h - 14.0,
        n = cameras.len(),
        p = points.len()
    );
    svg
}

/// Horizontal bars (stage times): (label, value, note) with the value axis in `unit`.
pub fn bars(title: &str, unit: &str, rows: &[(String, f64, String)]) -> String {
    let row_h = 20.0;
    let (w, h) = (560.0, TOP + 10.0 + row_h * rows.len() as f64 + 10.0);
    let mut svg = String::new();
    open(&mut svg, w, h, title);
    let max = rows.iter().map(|r| r.1).fold(0.0, f64::max).max(1e-9);
    let (x0, bw) = (90.0, 330.0);
    for (i, (label, v, note)) in rows.iter().enumerate() {
        let y = TOP + 10.0 + row_h * i as f64;
        let len = (v / max * bw).max(1.0);
        let _ = write!(
            svg,
            r##"<text x="{tx}" y="{ty}" text-anchor="end">{l}</text><rect x="{x0}" y="{y}" width="{len:.1}" height="14" fill="#4a7bd0"/><text x="{vx:.1}" y="{ty}">{v} {unit} {n}</text>"##,
            tx = x0 - 6.0,
            ty = y + 11.0,
            l = escape(label),
            vx = x0 + len + 6.0,
            v = fmt_seconds(*v),
            unit = escape(unit),
            n = escape(note)
        );
    }
    svg.push_str("</svg>");
    svg
}

fn fmt_seconds(v: f64) -> String {
    if v >= 100.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.1}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(nice_ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        assert_eq!(nice_ticks(13.2, 15.8, 4), vec![13.5, 14.0, 14.5, 15.0, 15.5]);
    }

    #[test]
    fn a_chart_draws_one_polyline_per_series_and_survives_no_data() {
        let chart = LineChart {
            title: "loss",
            x_label: "step",
            y_label: "loss",
            log_y: true,
            series: vec![Series::line("a", "red", vec![(1.0, 10.0), (2.0, 1.0), (3.0, 0.0)]), Series::line("b", "blue", vec![(1.0, 2.0), (3.0, 0.5)])],
            markers: vec![Marker { x: 2.0, label: "kernel".into() }],
        };
        let svg = chart.to_svg();
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert!(svg.contains(">kernel<"));
        let empty = LineChart { series: vec![], markers: vec![], ..chart };
        assert!(empty.to_svg().contains("no data"));
    }
}
