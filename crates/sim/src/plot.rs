//! A small SVG line chart for the evaluation's sweeps: numeric x, one or more series,
//! axes with round ticks, a legend. No I/O: the caller writes the string.

use pvfleet_core::export::xml_escape;
use std::fmt::Write as _;

/// One line of a chart.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend text.
    pub name: String,
    /// Stroke colour (CSS).
    pub colour: &'static str,
    /// (x, y) points, x ascending.
    pub points: Vec<(f64, f64)>,
}

fn nice_step(range: f64, ticks: f64) -> f64 {
    let raw = (range / ticks).max(1e-12);
    let p = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|k| k * p)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * p)
}

/// Renders a line chart, 720 × 420 px. A vertical marker is drawn at `marker_x` when given
/// (the chosen setting).
pub fn line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    marker_x: Option<f64>,
) -> String {
    let (w, h) = (720.0, 420.0);
    let (l, r, t, b) = (70.0, 20.0, 40.0, 60.0);
    let all = series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1, mut y1) = (f64::MAX, f64::MIN, 0.0f64);
    for &(x, y) in all {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y1 = y1.max(y);
    }
    if x0 >= x1 {
        x1 = x0 + 1.0;
    }
    let ystep = nice_step(y1.max(1.0), 5.0);
    let ymax = (y1 / ystep).ceil().max(1.0) * ystep;
    let px = |x: f64| l + (x - x0) / (x1 - x0) * (w - l - r);
    let py = |y: f64| h - b - y / ymax * (h - t - b);
    let mut s = String::new();
    let _ = write!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" \
         viewBox=\"0 0 {w} {h}\" font-family=\"DejaVu Sans, Arial, sans-serif\" font-size=\"12\">\
         <rect width=\"100%\" height=\"100%\" fill=\"#fff\"/>\
         <text x=\"{}\" y=\"22\" font-size=\"15\" font-weight=\"bold\" text-anchor=\"middle\">{}</text>",
        w / 2.0,
        xml_escape(title)
    );
    // Grid and y ticks.
    let mut y = 0.0;
    while y <= ymax + 1e-9 {
        let _ = write!(
            s,
            "<line x1=\"{l}\" x2=\"{}\" y1=\"{yy:.1}\" y2=\"{yy:.1}\" stroke=\"#e3e3e3\"/>\
             <text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>",
            w - r,
            l - 6.0,
            py(y) + 4.0,
            y,
            yy = py(y)
        );
        y += ystep;
    }
    let xstep = nice_step(x1 - x0, 8.0);
    let mut x = (x0 / xstep).ceil() * xstep;
    while x <= x1 + 1e-9 {
        let _ = write!(
            s,
            "<line x1=\"{xx:.1}\" x2=\"{xx:.1}\" y1=\"{}\" y2=\"{}\" stroke=\"#999\"/>\
             <text x=\"{xx:.1}\" y=\"{}\" text-anchor=\"middle\">{}</text>",
            h - b,
            h - b + 5.0,
            h - b + 18.0,
            (x * 100.0).round() / 100.0,
            xx = px(x)
        );
        x += xstep;
    }
    let _ = write!(
        s,
        "<line x1=\"{l}\" x2=\"{l}\" y1=\"{t}\" y2=\"{}\" stroke=\"#333\"/>\
         <line x1=\"{l}\" x2=\"{}\" y1=\"{}\" y2=\"{}\" stroke=\"#333\"/>\
         <text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{}</text>\
         <text transform=\"translate(18 {}) rotate(-90)\" text-anchor=\"middle\">{}</text>",
        h - b,
        w - r,
        h - b,
        h - b,
        (l + w - r) / 2.0,
        h - 22.0,
        xml_escape(x_label),
        (t + h - b) / 2.0,
        xml_escape(y_label)
    );
    if let Some(m) = marker_x {
        let _ = write!(
            s,
            "<line x1=\"{xx:.1}\" x2=\"{xx:.1}\" y1=\"{t}\" y2=\"{}\" stroke=\"#888\" \
             stroke-dasharray=\"4 3\"/>",
            h - b,
            xx = px(m)
        );
    }
    for (k, ser) in series.iter().enumerate() {
        let pts: Vec<String> = ser
            .points
            .iter()
            .map(|&(x, y)| format!("{:.1},{:.1}", px(x), py(y)))
            .collect();
        let _ = write!(
            s,
            "<polyline fill=\"none\" stroke=\"{c}\" stroke-width=\"2\" points=\"{}\"/>",
            pts.join(" "),
            c = ser.colour
        );
        for &(x, y) in &ser.points {
            let _ = write!(
                s,
                "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"3\" fill=\"{}\"/>",
                px(x),
                py(y),
                ser.colour
            );
        }
        let ly = t + 8.0 + k as f64 * 18.0;
        let _ = write!(
            s,
            "<line x1=\"{}\" x2=\"{}\" y1=\"{ly}\" y2=\"{ly}\" stroke=\"{c}\" stroke-width=\"3\"/>\
             <text x=\"{}\" y=\"{}\">{}</text>",
            w - r - 190.0,
            w - r - 166.0,
            w - r - 160.0,
            ly + 4.0,
            xml_escape(&ser.name),
            c = ser.colour
        );
    }
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chart_draws_every_point_and_names_its_series() {
        let svg = line_chart(
            "t <1>",
            "eps (m)",
            "count",
            &[
                Series {
                    name: "duplicates".into(),
                    colour: "#c00",
                    points: vec![(0.25, 40.0), (1.0, 5.0), (3.0, 0.0)],
                },
                Series {
                    name: "over-merges".into(),
                    colour: "#00c",
                    points: vec![(0.25, 0.0), (1.0, 3.0), (3.0, 30.0)],
                },
            ],
            Some(1.0),
        );
        assert_eq!(svg.matches("<circle").count(), 6);
        assert!(svg.contains("duplicates") && svg.contains("over-merges"));
        assert!(svg.contains("t &lt;1&gt;"));
        assert!(svg.contains("stroke-dasharray"));
        assert!(svg.ends_with("</svg>\n"));
    }

    #[test]
    fn ticks_are_round() {
        assert_eq!(nice_step(40.0, 5.0), 10.0);
        assert_eq!(nice_step(2.75, 8.0), 0.5);
        assert_eq!(nice_step(1.0, 5.0), 0.2);
    }
}
