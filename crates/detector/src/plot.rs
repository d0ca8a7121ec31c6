//! Pictures of evaluation results: precision–recall curves of several detectors in one
//! SVG (`pvdetect pr-plot`), hand-written so the crate needs no plotting library.

use pvfleet_core::export::xml_escape;
use std::fmt::Write;

/// One curve: its legend and its `(recall, precision)` points, recall rising.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    /// The legend.
    pub label: String,
    /// `(recall, precision)`, both in [0, 1].
    pub points: Vec<(f64, f64)>,
}

const COLOURS: [&str; 8] = [
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
];

/// The curves on one recall × precision plot, with axes, grid and legend.
pub fn pr_svg(title: &str, curves: &[Curve]) -> String {
    let (w, h) = (640.0, 480.0 + 18.0 * curves.len() as f64);
    let (left, top, size_x, size_y) = (60.0, 40.0, 540.0, 380.0);
    let x = |r: f64| left + r.clamp(0.0, 1.0) * size_x;
    let y = |p: f64| top + (1.0 - p.clamp(0.0, 1.0)) * size_y;
    let mut s = String::new();
    let _ = write!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" \
         viewBox=\"0 0 {w} {h}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <text x=\"{}\" y=\"24\" text-anchor=\"middle\" font-size=\"14\">{}</text>\n",
        w / 2.0,
        xml_escape(title)
    );
    for k in 0..=10 {
        let v = k as f64 / 10.0;
        let _ = writeln!(
            s,
            "<line x1=\"{0}\" y1=\"{1}\" x2=\"{0}\" y2=\"{2}\" stroke=\"#ddd\"/>\
             <line x1=\"{3}\" y1=\"{4}\" x2=\"{5}\" y2=\"{4}\" stroke=\"#ddd\"/>\
             <text x=\"{0}\" y=\"{6}\" text-anchor=\"middle\">{v:.1}</text>\
             <text x=\"{7}\" y=\"{8}\" text-anchor=\"end\">{v:.1}</text>",
            x(v),
            top,
            top + size_y,
            left,
            y(v),
            left + size_x,
            top + size_y + 16.0,
            left - 6.0,
            y(v) + 4.0,
        );
    }
    let _ = write!(
        s,
        "<rect x=\"{left}\" y=\"{top}\" width=\"{size_x}\" height=\"{size_y}\" fill=\"none\" stroke=\"black\"/>\n\
         <text x=\"{}\" y=\"{}\" text-anchor=\"middle\">recall</text>\n\
         <text x=\"16\" y=\"{}\" text-anchor=\"middle\" transform=\"rotate(-90 16 {})\">precision</text>\n",
        left + size_x / 2.0,
        top + size_y + 34.0,
        top + size_y / 2.0,
        top + size_y / 2.0,
    );
    for (i, c) in curves.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let path: Vec<String> = c
            .points
            .iter()
            .filter(|(r, p)| r.is_finite() && p.is_finite())
            .map(|(r, p)| format!("{:.1},{:.1}", x(*r), y(*p)))
            .collect();
        if !path.is_empty() {
            let _ = writeln!(
                s,
                "<polyline fill=\"none\" stroke=\"{colour}\" stroke-width=\"2\" points=\"{}\"/>",
                path.join(" ")
            );
        }
        let ly = top + size_y + 56.0 + 18.0 * i as f64;
        let _ = writeln!(
            s,
            "<line x1=\"{left}\" y1=\"{0}\" x2=\"{1}\" y2=\"{0}\" stroke=\"{colour}\" stroke-width=\"3\"/>\
             <text x=\"{2}\" y=\"{3}\">{4}</text>",
            ly,
            left + 24.0,
            left + 30.0,
            ly + 4.0,
            xml_escape(&c.label)
        );
    }
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curves_become_polylines_with_escaped_legends() {
        let curves = vec![
            Curve {
                label: "fusion <L_pal> & co".into(),
                points: vec![(0.0, 1.0), (0.5, 0.8), (1.0, 0.2)],
            },
            Curve {
                label: "empty".into(),
                points: vec![],
            },
        ];
        let svg = pr_svg("PR", &curves);
        assert_eq!(svg.matches("<polyline").count(), 1);
        assert!(svg.contains("fusion &lt;L_pal&gt; &amp; co"));
        // Recall 0.5, precision 0.8 at x = 60 + 270, y = 40 + 0.2 × 380.
        assert!(svg.contains("330.0,116.0"), "{svg}");
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    }
}
