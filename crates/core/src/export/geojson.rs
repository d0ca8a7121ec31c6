//! RFC 7946 GeoJSON: a FeatureCollection with one Feature per defect, streamed.
//!
//! Coordinates are `[longitude, latitude]` as RFC 7946 requires (the v1 report's
//! `[lat, lon]` survives only in the `centroid_wgs84` property). Exterior rings are
//! counter-clockwise and closed; a polygon that crosses the antimeridian is split into a
//! MultiPolygon at ±180° (RFC 7946 §3.1.9).

use super::{for_each_field, round_deg, Field};
use crate::geodesy::LatLon;
use crate::merge::DefectSummary;
use serde_json::{json, Value};
use std::io::{self, Write};

/// Writes a FeatureCollection one feature at a time.
///
/// ```
/// use pvfleet_core::export::geojson::GeoJsonWriter;
/// let mut out = Vec::new();
/// let w = GeoJsonWriter::new(&mut out).unwrap();
/// w.finish().unwrap();
/// assert_eq!(String::from_utf8(out).unwrap(), "{\"type\":\"FeatureCollection\",\"features\":[\n]}\n");
/// ```
pub struct GeoJsonWriter<W: Write> {
    out: W,
    count: u64,
    /// One structured field's JSON text, reused.
    json: String,
}

impl<W: Write> GeoJsonWriter<W> {
    /// Starts the collection.
    pub fn new(mut out: W) -> io::Result<Self> {
        out.write_all(b"{\"type\":\"FeatureCollection\",\"features\":[")?;
        Ok(Self {
            out,
            count: 0,
            json: String::new(),
        })
    }

    /// Writes one defect as a Feature. Written directly (keys in serde_json's sorted order,
    /// the same bytes as serialising the Feature object), with the properties streamed from
    /// [`for_each_field`]: building a JSON map per defect was most of the export's cost.
    pub fn write(&mut self, d: &DefectSummary) -> io::Result<()> {
        let out = &mut self.out;
        out.write_all(if self.count == 0 { b"\n" } else { b",\n" })?;
        out.write_all(b"{\"geometry\":")?;
        serde_json::to_writer(&mut *out, &geometry(&d.polygon))?;
        out.write_all(b",\"id\":")?;
        serde_json::to_writer(&mut *out, &d.id)?;
        out.write_all(b",\"properties\":{")?;
        let mut first = true;
        let mut result = Ok(());
        let json = &mut self.json;
        for_each_field(d, |k, v| {
            if result.is_err() {
                return;
            }
            result = (|| -> io::Result<()> {
                if !first {
                    out.write_all(b",")?;
                }
                first = false;
                serde_json::to_writer(&mut *out, k)?;
                out.write_all(b":")?;
                match v {
                    Field::Str(s) => serde_json::to_writer(&mut *out, s)?,
                    Field::Text(s) => serde_json::to_writer(&mut *out, &s)?,
                    Field::Num(x) => match serde_json::Number::from_f64(x) {
                        Some(n) => write!(out, "{n}")?,
                        None => out.write_all(b"null")?,
                    },
                    Field::Int(n) => write!(out, "{n}")?,
                    Field::Null => out.write_all(b"null")?,
                    Field::Json(v) => serde_json::to_writer(&mut *out, &v)?,
                    other => {
                        json.clear();
                        other.push_json(json);
                        out.write_all(json.as_bytes())?;
                    }
                }
                Ok(())
            })();
        });
        result?;
        out.write_all(b"},\"type\":\"Feature\"}")?;
        self.count += 1;
        Ok(())
    }

    /// The underlying writer (a streaming caller drains a buffer between features).
    pub fn get_mut(&mut self) -> &mut W {
        &mut self.out
    }

    /// Closes the collection and returns the writer and the number of features written.
    pub fn finish(mut self) -> io::Result<(W, u64)> {
        self.out.write_all(b"\n]}\n")?;
        self.out.flush()?;
        Ok((self.out, self.count))
    }
}

/// Writes every defect of an iterator as one FeatureCollection; returns the count.
pub fn write_geojson<'a, W: Write>(
    out: W,
    defects: impl IntoIterator<Item = &'a DefectSummary>,
) -> io::Result<u64> {
    let mut w = GeoJsonWriter::new(out)?;
    for d in defects {
        w.write(d)?;
    }
    Ok(w.finish()?.1)
}

fn ring_json(ring: &[(f64, f64)]) -> Value {
    let mut coords: Vec<[f64; 2]> = ring
        .iter()
        .map(|&(lon, lat)| [round_deg(lon), round_deg(lat)])
        .collect();
    if let Some(&first) = coords.first() {
        coords.push(first);
    }
    json!([coords])
}

/// The GeoJSON geometry of an open WGS84 ring: a Polygon, or a MultiPolygon when the
/// ring crosses the antimeridian.
pub fn geometry(ring: &[LatLon]) -> Value {
    // Unwrap longitudes so the ring is continuous, then see whether it leaves [-180, 180].
    let mut pts: Vec<(f64, f64)> = Vec::with_capacity(ring.len());
    for p in ring {
        let lon = match pts.last() {
            Some(&(prev, _)) => prev + crate::geodesy::wrap_lon_deg(p.lon_deg - prev),
            None => p.lon_deg,
        };
        pts.push((lon, p.lat_deg));
    }
    let max = pts.iter().map(|p| p.0).fold(f64::MIN, f64::max);
    let min = pts.iter().map(|p| p.0).fold(f64::MAX, f64::min);
    // Keep the part inside [-180, 180] and move the part beyond the cut by a full turn.
    let (keep, moved) = if max > 180.0 {
        (
            clip(&pts, 180.0, true),
            shifted(clip(&pts, 180.0, false), -360.0),
        )
    } else if min < -180.0 {
        (
            clip(&pts, -180.0, false),
            shifted(clip(&pts, -180.0, true), 360.0),
        )
    } else {
        return json!({"type": "Polygon", "coordinates": ring_json(&pts)});
    };
    let parts: Vec<Value> = [keep, moved]
        .iter()
        .filter(|r| r.len() >= 3)
        .map(|r| ring_json(r))
        .collect();
    json!({"type": "MultiPolygon", "coordinates": parts})
}

fn shifted(ring: Vec<(f64, f64)>, by: f64) -> Vec<(f64, f64)> {
    ring.into_iter().map(|(x, y)| (x + by, y)).collect()
}

/// Sutherland–Hodgman clip of a ring against the meridian `x = cut`, keeping `x ≤ cut`
/// (`below`) or `x ≥ cut`.
fn clip(pts: &[(f64, f64)], cut: f64, below: bool) -> Vec<(f64, f64)> {
    let inside = |p: (f64, f64)| if below { p.0 <= cut } else { p.0 >= cut };
    let mut out = Vec::new();
    for i in 0..pts.len() {
        let (a, b) = (pts[i], pts[(i + 1) % pts.len()]);
        let (ia, ib) = (inside(a), inside(b));
        if ia {
            out.push(a);
        }
        if ia != ib {
            let t = (cut - a.0) / (b.0 - a.0);
            out.push((cut, a.1 + t * (b.1 - a.1)));
        }
    }
    out.dedup();
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::export::fixtures;

    #[test]
    fn golden_file() {
        let mut out = Vec::new();
        let n = write_geojson(&mut out, &fixtures::defects()).unwrap();
        assert_eq!(n, 3);
        let text = String::from_utf8(out).unwrap();
        crate::testutil::assert_golden("defects.geojson", &text);
    }

    #[test]
    fn output_is_rfc7946_shaped() {
        let mut out = Vec::new();
        write_geojson(&mut out, &fixtures::defects()).unwrap();
        let v: Value = serde_json::from_slice(&out).unwrap();
        assert_eq!(v["type"], "FeatureCollection");
        let features = v["features"].as_array().unwrap();
        assert_eq!(features.len(), 3);
        let f0 = &features[0];
        // [lon, lat] in geometry; [lat, lon] in centroid_wgs84.
        let first = &f0["geometry"]["coordinates"][0][0];
        assert!((first[0].as_f64().unwrap() - 26.98).abs() < 0.01);
        assert!((first[1].as_f64().unwrap() - 49.40).abs() < 0.01);
        assert!((f0["properties"]["centroid_wgs84"][0].as_f64().unwrap() - 49.40).abs() < 0.01);
        let ring = f0["geometry"]["coordinates"][0].as_array().unwrap();
        assert_eq!(ring.first(), ring.last(), "rings are closed");
        assert_eq!(f0["properties"]["observations"], 2);
        // The antimeridian defect is split into two parts, each within [-180, 180].
        let am = &features[2]["geometry"];
        assert_eq!(am["type"], "MultiPolygon");
        for part in am["coordinates"].as_array().unwrap() {
            for c in part[0].as_array().unwrap() {
                let lon = c[0].as_f64().unwrap();
                assert!((-180.0..=180.0).contains(&lon), "{lon}");
            }
        }
    }
}
