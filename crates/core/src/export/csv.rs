//! CSV (RFC 4180) for spreadsheets and warranty claims: one row per defect with its ΔT and
//! image links. Fields that a spreadsheet would run as a formula are defused.

use crate::merge::DefectSummary;
use chrono::SecondsFormat;
use std::io::{self, Write};

/// The header row, in column order.
pub const COLUMNS: [&str; 31] = [
    "id",
    "class",
    "label",
    "severity",
    "coa",
    "conf_max",
    "temp_peak_c",
    "delta_t_k",
    "lat",
    "lon",
    "area_m2",
    "power_loss_fraction",
    "observations",
    "flights",
    "uavs",
    "first_seen",
    "last_seen",
    "status",
    "evidence_state",
    "p_real",
    "flights_seen",
    "flights_covering",
    "capture_validity",
    "module_id",
    "inverter",
    "combiner",
    "string",
    "table",
    "site_id",
    "rgb",
    "tiff",
];

/// A CSV field: quoted when it holds a comma, quote or line break; a text starting with
/// `=`, `+`, `-` or `@` (that is not a number) gets a leading `'`, so no spreadsheet runs it.
pub fn field(s: &str) -> String {
    let s = if s.starts_with(['=', '+', '-', '@']) && s.parse::<f64>().is_err() {
        format!("'{s}")
    } else {
        s.to_string()
    };
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s
    }
}

/// Writes defects as CSV rows, one at a time.
pub struct CsvWriter<W: Write> {
    out: W,
    count: u64,
}

impl<W: Write> CsvWriter<W> {
    /// Writes the header row.
    pub fn new(mut out: W) -> io::Result<Self> {
        out.write_all(COLUMNS.join(",").as_bytes())?;
        out.write_all(b"\r\n")?;
        Ok(CsvWriter { out, count: 0 })
    }

    /// Writes one defect.
    pub fn write(&mut self, d: &DefectSummary) -> io::Result<()> {
        let opt = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
        let media = d.media.as_ref();
        let row = [
            d.id.clone(),
            d.class.name().to_string(),
            d.label.clone(),
            d.coa.severity().to_string(),
            d.coa.number().to_string(),
            d.conf_max.to_string(),
            opt(d.temp_peak_c),
            opt(d.delta_t_k.map(|t| (t * 1e3).round() / 1e3)),
            super::round_deg(d.centroid.lat_deg).to_string(),
            super::round_deg(d.centroid.lon_deg).to_string(),
            ((d.area_m2 * 1e4).round() / 1e4).to_string(),
            d.power_loss_fraction.to_string(),
            d.observation_count.to_string(),
            d.flight_count.to_string(),
            d.uav_count.to_string(),
            d.first_seen.to_rfc3339_opts(SecondsFormat::AutoSi, true),
            d.last_seen.to_rfc3339_opts(SecondsFormat::AutoSi, true),
            d.attribute_text("status"),
            d.attribute_text("evidence_state"),
            d.attribute_text("p_real"),
            d.attribute_text("flights_seen"),
            d.attribute_text("flights_covering"),
            d.attribute_text("capture_validity"),
            d.attribute_text("module_id"),
            d.attribute_text("inverter"),
            d.attribute_text("combiner"),
            d.attribute_text("string"),
            d.attribute_text("table"),
            d.attribute_text("site_id"),
            media.and_then(|m| m.rgb.clone()).unwrap_or_default(),
            media.and_then(|m| m.tiff.clone()).unwrap_or_default(),
        ];
        let fields: Vec<String> = row.iter().map(|f| field(f)).collect();
        self.out.write_all(fields.join(",").as_bytes())?;
        self.out.write_all(b"\r\n")?;
        self.count += 1;
        Ok(())
    }

    /// The underlying writer (a streaming caller drains a buffer between rows).
    pub fn get_mut(&mut self) -> &mut W {
        &mut self.out
    }

    /// Flushes; returns the writer and the number of rows written.
    pub fn finish(mut self) -> io::Result<(W, u64)> {
        self.out.flush()?;
        Ok((self.out, self.count))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_quoted_and_defused() {
        assert_eq!(field("plain"), "plain");
        assert_eq!(field("a,b"), "\"a,b\"");
        assert_eq!(field("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(field("=HYPERLINK(\"x\")"), "\"'=HYPERLINK(\"\"x\"\")\"");
        assert_eq!(field("-12.5"), "-12.5");
    }

    #[test]
    fn golden_file() {
        let mut w = CsvWriter::new(Vec::new()).unwrap();
        for d in crate::export::fixtures::defects() {
            w.write(&d).unwrap();
        }
        let (out, n) = w.finish().unwrap();
        assert_eq!(n, 3);
        crate::testutil::assert_golden("defects.csv", &String::from_utf8(out).unwrap());
    }
}
