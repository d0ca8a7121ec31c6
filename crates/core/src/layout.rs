//! A site's module layout: the as-built footprints of its PV modules, with the owner's ids,
//! imported from GeoJSON (RFC 7946, `[lon, lat]`) or KML; and the lookup of the module a
//! WGS84 point lies on.
//!
//! Module-aware consolidation uses it to keep defects on neighbouring modules apart: on real
//! plants module centres are about 1.0 m apart across rows, so eps = 1 m chains them.

use crate::geodesy::{LatLon, LocalFrame};
use crate::report::distance_to_polygon;
use std::collections::{BTreeMap, HashMap};

/// One module: its id, footprint (open ring, WGS84), the owner's properties as the file
/// gave them, and its place in the electrical hierarchy read from them.
#[derive(Debug, Clone, PartialEq)]
pub struct Module {
    /// The owner's module id.
    pub id: String,
    /// Footprint, open ring, WGS84 [lat, lon].
    pub ring: Vec<LatLon>,
    /// Every property of the feature (GeoJSON `properties`, KML `ExtendedData`), as text.
    pub properties: BTreeMap<String, String>,
    /// Its inverter, combiner, string and table, by the [`FieldMap`] the layout was read
    /// with.
    pub hierarchy: Hierarchy,
}

impl Module {
    /// A module with no properties.
    pub fn new(id: impl Into<String>, ring: Vec<LatLon>) -> Module {
        Module {
            id: id.into(),
            ring,
            properties: BTreeMap::new(),
            hierarchy: Hierarchy::default(),
        }
    }
}

/// A module's place in the plant's electrical hierarchy (what an O&M crew works by).
#[derive(Debug, Clone, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Hierarchy {
    /// The inverter it feeds.
    pub inverter: Option<String>,
    /// The combiner box of its string.
    pub combiner: Option<String>,
    /// Its string.
    pub string: Option<String>,
    /// Its table (mounting structure, tracker row).
    pub table: Option<String>,
}

/// Which owner property names give each level of the [`Hierarchy`]: the first property of
/// a module whose name matches one of a level's names (case, spaces, `_`, `-` and `.`
/// ignored) gives that level.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FieldMap {
    /// Names of the inverter property.
    pub inverter: Vec<String>,
    /// Names of the combiner property.
    pub combiner: Vec<String>,
    /// Names of the string property.
    pub string: Vec<String>,
    /// Names of the table property.
    pub table: Vec<String>,
}

impl Default for FieldMap {
    /// The names common in as-built layouts, English and Spanish (the Pampa layout's
    /// `Mesa` is its table): docs/LAYOUT.md.
    fn default() -> Self {
        let v = |names: &[&str]| names.iter().map(|s| s.to_string()).collect();
        FieldMap {
            inverter: v(&["inverter", "inverter_id", "inv", "inversor"]),
            combiner: v(&[
                "combiner",
                "combiner_box",
                "combiner_id",
                "cb",
                "string_box",
                "caja",
            ]),
            string: v(&["string", "string_id", "str", "cadena", "string_no"]),
            table: v(&["table", "table_id", "mesa", "tracker", "rack", "structure"]),
        }
    }
}

/// A property name as [`FieldMap`] compares it.
fn folded(name: &str) -> String {
    name.chars()
        .filter(|c| !matches!(c, ' ' | '_' | '-' | '.'))
        .flat_map(char::to_lowercase)
        .collect()
}

impl FieldMap {
    /// The map with one level's names replaced (`level`: inverter, combiner, string, table);
    /// `None` for an unknown level.
    pub fn with(mut self, level: &str, names: Vec<String>) -> Option<FieldMap> {
        match level {
            "inverter" => self.inverter = names,
            "combiner" => self.combiner = names,
            "string" => self.string = names,
            "table" => self.table = names,
            _ => return None,
        }
        Some(self)
    }

    /// A module's hierarchy from its properties.
    pub fn hierarchy(&self, properties: &BTreeMap<String, String>) -> Hierarchy {
        let folded_props: Vec<(String, &String)> =
            properties.iter().map(|(k, v)| (folded(k), v)).collect();
        let find = |names: &[String]| {
            names.iter().find_map(|n| {
                let n = folded(n);
                folded_props
                    .iter()
                    .find(|(k, v)| *k == n && !v.trim().is_empty())
                    .map(|(_, v)| v.trim().to_string())
            })
        };
        Hierarchy {
            inverter: find(&self.inverter),
            combiner: find(&self.combiner),
            string: find(&self.string),
            table: find(&self.table),
        }
    }
}

/// Why a layout could not be read.
#[derive(Debug, thiserror::Error)]
pub enum LayoutError {
    /// Not JSON, or not a FeatureCollection.
    #[error("module layout: {0}")]
    Format(String),
    /// A feature without a usable polygon or id.
    #[error("module layout, feature {index}: {message}")]
    Feature {
        /// Feature index.
        index: usize,
        /// What is wrong.
        message: String,
    },
    /// The same id twice.
    #[error("module layout: module id {0:?} appears twice")]
    DuplicateId(String),
    /// No modules at all.
    #[error("module layout holds no modules")]
    Empty,
}

/// A module layout with a grid index for point lookups.
#[derive(Debug, Clone)]
pub struct ModuleLayout {
    modules: Vec<Module>,
    frame: LocalFrame,
    local: Vec<Vec<(f64, f64)>>,
    cell_m: f64,
    grid: HashMap<(i64, i64), Vec<u32>>,
}

/// Points farther than this outside every footprint are "off the layout".
pub const SNAP_TOLERANCE_M: f64 = 0.25;

impl ModuleLayout {
    /// Builds the index over modules (ids must be unique).
    pub fn new(modules: Vec<Module>) -> Result<ModuleLayout, LayoutError> {
        if modules.is_empty() {
            return Err(LayoutError::Empty);
        }
        let mut seen = std::collections::HashSet::new();
        for m in &modules {
            if !seen.insert(m.id.as_str()) {
                return Err(LayoutError::DuplicateId(m.id.clone()));
            }
        }
        let frame = LocalFrame::new(modules[0].ring[0]);
        let local: Vec<Vec<(f64, f64)>> = modules
            .iter()
            .map(|m| m.ring.iter().map(|p| frame.to_local(*p)).collect())
            .collect();
        let cell_m = 4.0;
        let mut grid: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
        for (i, ring) in local.iter().enumerate() {
            let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
            for &(x, y) in ring {
                x0 = x0.min(x - SNAP_TOLERANCE_M);
                y0 = y0.min(y - SNAP_TOLERANCE_M);
                x1 = x1.max(x + SNAP_TOLERANCE_M);
                y1 = y1.max(y + SNAP_TOLERANCE_M);
            }
            for cx in (x0 / cell_m).floor() as i64..=(x1 / cell_m).floor() as i64 {
                for cy in (y0 / cell_m).floor() as i64..=(y1 / cell_m).floor() as i64 {
                    grid.entry((cx, cy)).or_default().push(i as u32);
                }
            }
        }
        Ok(ModuleLayout {
            modules,
            frame,
            local,
            cell_m,
            grid,
        })
    }

    /// The modules, in import order (a module's index is its position here).
    pub fn modules(&self) -> &[Module] {
        &self.modules
    }

    /// Re-reads every module's hierarchy from its properties with another field map.
    pub fn remap(&mut self, map: &FieldMap) {
        for m in &mut self.modules {
            m.hierarchy = map.hierarchy(&m.properties);
        }
    }

    /// Reads a layout from GeoJSON or KML, whichever the text is (KML starts with `<`).
    pub fn from_text(text: &str) -> Result<ModuleLayout, LayoutError> {
        if text.trim_start().starts_with('<') {
            Self::from_kml(text)
        } else {
            Self::from_geojson(text)
        }
    }

    /// The index of the module a point lies on (or within [`SNAP_TOLERANCE_M`] of, the
    /// nearest); `None` off the layout.
    pub fn locate(&self, p: LatLon) -> Option<u32> {
        let (x, y) = self.frame.to_local(p);
        let cell = (
            (x / self.cell_m).floor() as i64,
            (y / self.cell_m).floor() as i64,
        );
        let mut best: Option<(f64, u32)> = None;
        for &i in self.grid.get(&cell)? {
            let d = distance_to_polygon((x, y), &self.local[i as usize]);
            if d <= SNAP_TOLERANCE_M && best.is_none_or(|(bd, bi)| d < bd || (d == bd && i < bi)) {
                best = Some((d, i));
            }
        }
        best.map(|b| b.1)
    }

    /// Reads a GeoJSON FeatureCollection of Polygon (or single-polygon MultiPolygon)
    /// features; the id is the `module_id` property, else `id`, else the feature's `id`.
    pub fn from_geojson(text: &str) -> Result<ModuleLayout, LayoutError> {
        let v: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| LayoutError::Format(format!("not JSON: {e}")))?;
        let features = v["features"]
            .as_array()
            .ok_or_else(|| LayoutError::Format("expected a FeatureCollection".into()))?;
        let mut modules = Vec::with_capacity(features.len());
        for (index, f) in features.iter().enumerate() {
            let err = |message: &str| LayoutError::Feature {
                index,
                message: message.into(),
            };
            let props = &f["properties"];
            let id = [&props["module_id"], &props["id"], &f["id"]]
                .iter()
                .find_map(|x| match x {
                    serde_json::Value::String(s) if !s.is_empty() => Some(s.clone()),
                    serde_json::Value::Number(n) => Some(n.to_string()),
                    _ => None,
                })
                .ok_or_else(|| err("no module_id, id property or feature id"))?;
            let g = &f["geometry"];
            let rings = match g["type"].as_str() {
                Some("Polygon") => &g["coordinates"],
                Some("MultiPolygon") => &g["coordinates"][0],
                _ => return Err(err("geometry must be a Polygon")),
            };
            let outer = rings[0]
                .as_array()
                .ok_or_else(|| err("polygon without a ring"))?;
            let ring: Option<Vec<LatLon>> = outer
                .iter()
                .map(|c| Some(LatLon::new(c[1].as_f64()?, c[0].as_f64()?)))
                .collect();
            let ring = crate::report::open_ring(&ring.ok_or_else(|| err("bad coordinates"))?);
            if ring.len() < 3 {
                return Err(err("a footprint needs at least 3 distinct vertices"));
            }
            let properties: BTreeMap<String, String> = props
                .as_object()
                .map(|o| {
                    o.iter()
                        .filter_map(|(k, v)| {
                            let text = match v {
                                serde_json::Value::String(s) => s.clone(),
                                serde_json::Value::Number(n) => n.to_string(),
                                serde_json::Value::Bool(b) => b.to_string(),
                                _ => return None,
                            };
                            Some((k.clone(), text))
                        })
                        .collect()
                })
                .unwrap_or_default();
            let hierarchy = FieldMap::default().hierarchy(&properties);
            modules.push(Module {
                id,
                ring,
                properties,
                hierarchy,
            });
        }
        ModuleLayout::new(modules)
    }

    /// Reads a KML document of Placemarks with Polygon footprints (such as the Pampa
    /// layout); the id is the first ExtendedData value named like `Id…`, else the
    /// Placemark's name, else its `id` attribute.
    pub fn from_kml(text: &str) -> Result<ModuleLayout, LayoutError> {
        let doc: kml::Kml = text
            .parse()
            .map_err(|e| LayoutError::Format(format!("not KML: {e}")))?;
        let mut modules = Vec::new();
        let mut index = 0;
        collect_kml(&doc, &mut modules, &mut index)?;
        ModuleLayout::new(modules)
    }
}

fn collect_kml(k: &kml::Kml, out: &mut Vec<Module>, index: &mut usize) -> Result<(), LayoutError> {
    match k {
        kml::Kml::KmlDocument(d) => d
            .elements
            .iter()
            .try_for_each(|e| collect_kml(e, out, index)),
        kml::Kml::Document { elements, .. } => {
            elements.iter().try_for_each(|e| collect_kml(e, out, index))
        }
        kml::Kml::Folder(f) => f
            .elements
            .iter()
            .try_for_each(|e| collect_kml(e, out, index)),
        kml::Kml::Placemark(p) => {
            *index += 1;
            let Some(kml::types::Geometry::Polygon(poly)) = &p.geometry else {
                return Ok(());
            };
            let ring = crate::report::open_ring(
                &poly
                    .outer
                    .coords
                    .iter()
                    .map(|c| LatLon::new(c.y, c.x))
                    .collect::<Vec<_>>(),
            );
            // `<Data name="…"><value>` (Google Earth, the Pampa layout) or
            // `<SchemaData><SimpleData name="…">` (QGIS, ogr2ogr), in document order.
            let data: Vec<(String, String)> = p
                .children
                .iter()
                .filter(|c| c.name == "ExtendedData")
                .flat_map(|c| c.children.iter())
                .flat_map(|d| {
                    let simple = (d.name == "SchemaData").then_some(&d.children);
                    std::iter::once(d).chain(simple.into_iter().flatten())
                })
                .filter(|d| matches!(d.name.as_str(), "Data" | "SimpleData"))
                .filter_map(|d| {
                    let name = d.attrs.get("name")?.clone();
                    let value = match d.name.as_str() {
                        "SimpleData" => d.content.clone(),
                        _ => d
                            .children
                            .iter()
                            .find(|v| v.name == "value")
                            .and_then(|v| v.content.clone()),
                    }?;
                    Some((name, value))
                })
                .collect();
            // The id: the first value named like `Id…`.
            let from_data = data
                .iter()
                .find(|(n, _)| n.starts_with("Id"))
                .map(|(_, v)| v.clone());
            let mut properties = BTreeMap::new();
            for (n, v) in data {
                properties.entry(n).or_insert(v);
            }
            let id = from_data
                .or_else(|| p.name.clone())
                .or_else(|| p.attrs.get("id").cloned())
                .ok_or(LayoutError::Feature {
                    index: *index - 1,
                    message: "a Placemark without an id".into(),
                })?;
            if ring.len() >= 3 {
                let hierarchy = FieldMap::default().hierarchy(&properties);
                out.push(Module {
                    id,
                    ring,
                    properties,
                    hierarchy,
                });
            }
            Ok(())
        }
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geodesy::destination;

    fn grid_layout() -> ModuleLayout {
        // 3 rows of 4 modules, 2 m × 1 m, rows 1.05 m apart (centres).
        let o = LatLon::new(49.4, 26.98);
        let f = LocalFrame::new(o);
        let mut modules = Vec::new();
        for r in 0..3 {
            for c in 0..4 {
                let (x, y) = (c as f64 * 2.02, r as f64 * 1.05);
                let ring = [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)]
                    .iter()
                    .map(|(dx, dy)| f.to_geo((x + dx, y + dy)))
                    .collect();
                modules.push(Module::new(format!("R{r}C{c}"), ring));
            }
        }
        ModuleLayout::new(modules).unwrap()
    }

    #[test]
    fn points_snap_to_their_module() {
        let l = grid_layout();
        let o = LatLon::new(49.4, 26.98);
        let on = |x: f64, y: f64| destination(destination(o, 90.0, x), 0.0, y);
        assert_eq!(
            l.modules()[l.locate(on(1.0, 0.5)).unwrap() as usize].id,
            "R0C0"
        );
        assert_eq!(
            l.modules()[l.locate(on(3.0, 1.6)).unwrap() as usize].id,
            "R1C1"
        );
        // In the 5 cm gap between rows it goes to the nearer one, within tolerance.
        assert!(l.locate(on(1.0, 1.02)).is_some());
        assert_eq!(l.locate(on(50.0, 50.0)), None);
    }

    #[test]
    fn the_real_pampa_layout_reads() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../tests/data/pampa-layout/Paneles_BP-A-1.kml"
        );
        // The data ships with the repository: missing data fails the test.
        let text = std::fs::read_to_string(path)
            .unwrap_or_else(|e| panic!("cannot read the Pampa layout at {path}: {e}"));
        let l = ModuleLayout::from_kml(&text).unwrap();
        assert_eq!(l.modules().len(), 2560);
        assert_eq!(l.modules()[0].id, "001_001");
        // The owner's properties are kept; `Mesa` is the table.
        assert_eq!(l.modules()[0].properties["Zona PV"], "BP-A-1");
        assert_eq!(l.modules()[0].hierarchy.table.as_deref(), Some("Mesa_001"));
        assert_eq!(l.modules()[0].hierarchy.inverter, None);
        let tables: std::collections::BTreeSet<&str> = l
            .modules()
            .iter()
            .filter_map(|m| m.hierarchy.table.as_deref())
            .collect();
        assert!(tables.len() > 10, "{} tables", tables.len());
        let m = &l.modules()[10];
        let c = crate::geodesy::polygon_centroid(&m.ring).unwrap();
        assert_eq!(l.locate(c), Some(10));
    }

    #[test]
    fn a_layout_with_schema_data_takes_its_ids_from_the_simple_data() {
        // As QGIS and ogr2ogr write KML: typed fields in SchemaData, the name elsewhere.
        let pm = |name: &str, id: &str, lon: f64| {
            format!(
                "<Placemark><name>{name}</name><ExtendedData><SchemaData schemaUrl=\"#m\">\
                 <SimpleData name=\"Zone\">A</SimpleData><SimpleData name=\"Id panel\">{id}</SimpleData>\
                 </SchemaData></ExtendedData><Polygon><outerBoundaryIs><LinearRing><coordinates>\
                 {lon},-33.0 {lon2},-33.0 {lon2},-33.00001 {lon},-33.00001 {lon},-33.0\
                 </coordinates></LinearRing></outerBoundaryIs></Polygon></Placemark>",
                lon2 = lon + 0.00001
            )
        };
        let text = format!(
            "<?xml version=\"1.0\"?><kml xmlns=\"http://www.opengis.net/kml/2.2\"><Document>\
             <Schema name=\"m\" id=\"m\"><SimpleField type=\"string\" name=\"Id panel\"/></Schema>{}{}\
             </Document></kml>",
            pm("row 1", "P-001", -70.0),
            pm("row 1", "P-002", -69.9999)
        );
        let l = ModuleLayout::from_kml(&text).unwrap();
        let mut ids: Vec<&str> = l.modules().iter().map(|m| m.id.as_str()).collect();
        ids.sort_unstable();
        assert_eq!(ids, ["P-001", "P-002"]);
    }

    #[test]
    fn the_field_map_reads_the_hierarchy_and_can_be_overridden() {
        let fc = r#"{"type":"FeatureCollection","features":[
          {"type":"Feature","properties":{"module_id":"A-1","Inverter ID":"INV-03","String":12,"CB":"CB-3.2","Mesa":"T-7","note":""},
           "geometry":{"type":"Polygon","coordinates":[[[26.98,49.4],[26.98003,49.4],[26.98003,49.40001],[26.98,49.40001],[26.98,49.4]]]}}]}"#;
        let mut l = ModuleLayout::from_text(fc).unwrap();
        let h = &l.modules()[0].hierarchy;
        assert_eq!(h.inverter.as_deref(), Some("INV-03"));
        assert_eq!(h.string.as_deref(), Some("12"));
        assert_eq!(h.combiner.as_deref(), Some("CB-3.2"));
        assert_eq!(h.table.as_deref(), Some("T-7"));
        let map = FieldMap::default()
            .with("inverter", vec!["note".into(), "Mesa".into()])
            .unwrap();
        l.remap(&map);
        // An empty value does not count: the next name gives it.
        assert_eq!(l.modules()[0].hierarchy.inverter.as_deref(), Some("T-7"));
        assert!(FieldMap::default().with("transformer", vec![]).is_none());
    }

    #[test]
    fn geojson_layouts_read_and_duplicates_are_refused() {
        let fc = r#"{"type":"FeatureCollection","features":[
          {"type":"Feature","properties":{"module_id":"A-1"},"geometry":{"type":"Polygon","coordinates":[[[26.98,49.4],[26.98003,49.4],[26.98003,49.40001],[26.98,49.40001],[26.98,49.4]]]}}]}"#;
        let l = ModuleLayout::from_geojson(fc).unwrap();
        assert_eq!(l.modules()[0].id, "A-1");
        assert_eq!(l.modules()[0].ring.len(), 4);
        let dup = fc.replace("]}}]}", "]}},{\"type\":\"Feature\",\"properties\":{\"module_id\":\"A-1\"},\"geometry\":{\"type\":\"Polygon\",\"coordinates\":[[[26.98,49.4],[26.98003,49.4],[26.98003,49.40001]]]}}]}");
        assert!(matches!(
            ModuleLayout::from_geojson(&dup),
            Err(LayoutError::DuplicateId(_))
        ));
        assert!(ModuleLayout::from_geojson("{}").is_err());
    }
}
