//! Report v1 parsing and validation: the contract's example, and every rule with the JSON
//! pointer it must name.

use pvfleet_core::report::{parse_report, Limits, ProblemKind, Report};
use pvfleet_core::taxonomy::DefectClass;
use serde_json::{json, Value};

/// The report of DESIGN.md, with the optional fields.
fn design_example() -> Value {
    json!({
        "report_id": "7f1c9a2e-5d1b-4b8e-9a51-0c2d7e4f9a10",
        "site_id": "PV-PLANT-08",
        "uav": "M300 RTK",
        "flight_id": "2025-09-30-a",
        "ts_utc": "2025-09-30T10:12:33Z",
        "detections": [
            {"id": "clu_012a",
             "class": "hotspot_single",
             "conf": 0.91,
             "temp_C": 82.4,
             "centroid_wgs84": [49.407251, 26.984173],
             "polygon_wgs84": [[49.407249, 26.984170], [49.407252, 26.984175], [49.407247, 26.984178]],
             "media": {"rgb": "gs://bucket/vid123_03456.jpg", "tiff": "gs://bucket/vid123_03456.tif"},
             "observations": 3,
             "captured_utc": "2025-09-30T10:12:31Z"}
        ]
    })
}

fn parse(v: &Value) -> Result<Report, Vec<String>> {
    parse_report(v.to_string().as_bytes(), &Limits::default())
        .map_err(|r| r.problems.iter().map(ToString::to_string).collect())
}

fn problems(v: &Value) -> Vec<String> {
    parse(v).expect_err("the report must be rejected")
}

/// Asserts the report is rejected with a problem at `pointer` whose message contains `text`.
fn rejects(v: &Value, pointer: &str, text: &str) {
    let p = problems(v);
    assert!(
        p.iter()
            .any(|m| m.starts_with(&format!("{pointer}: ")) && m.contains(text)),
        "expected {pointer}: …{text}… in {p:#?}"
    );
}

fn with(mut v: Value, pointer: &str, new: Value) -> Value {
    *v.pointer_mut(pointer)
        .unwrap_or_else(|| panic!("no {pointer}")) = new;
    v
}

#[test]
fn design_example_parses_and_round_trips() {
    let v = design_example();
    let r = parse(&v).unwrap();
    assert_eq!(r.site_id, "PV-PLANT-08");
    assert_eq!(r.uav, "M300 RTK");
    let d = &r.detections[0];
    assert_eq!(d.class, DefectClass::HotspotSingle);
    assert_eq!(d.temp_c, Some(82.4));
    assert_eq!(d.centroid.lat_deg, 49.407251, "[lat, lon] order");
    assert_eq!(d.observations, Some(3));
    // Serialising gives back the very JSON that came in.
    assert_eq!(serde_json::to_value(&r).unwrap(), v);
    assert_eq!(parse(&serde_json::to_value(&r).unwrap()).unwrap(), r);
}

#[test]
fn the_papers_listing_is_accepted_verbatim() {
    // The paper's listing: no report_id, flight_id, observations or captured_utc.
    let body = br#"{
      "site_id": "PV-PLANT-08",
      "uav": "M300 RTK",
      "ts_utc": "2025-09-30T10:12:33Z",
      "detections": [
        {"id": "clu_012a",
         "class": "hotspot_single",
         "conf": 0.91,
         "temp_C": 82.4,
         "centroid_wgs84": [49.407251, 26.984173],
         "polygon_wgs84": [[49.407249,26.984170],[49.407252,26.984175],[49.407247,26.984178]],
         "media": {"rgb": "gs://bucket/vid123_03456.jpg",
                   "tiff": "gs://bucket/vid123_03456.tif"}}
      ]
    }"#;
    let r = parse_report(body, &Limits::default()).unwrap();
    assert_eq!(r.report_id, None);
    assert!(r.effective_id().starts_with("sha256:"));
}

#[test]
fn derived_report_id_ignores_formatting_but_not_content() {
    let mut v = design_example();
    v.as_object_mut().unwrap().remove("report_id");
    let compact = parse_report(v.to_string().as_bytes(), &Limits::default()).unwrap();
    let pretty = parse_report(
        serde_json::to_string_pretty(&v).unwrap().as_bytes(),
        &Limits::default(),
    )
    .unwrap();
    assert_eq!(compact.effective_id(), pretty.effective_id());
    let changed = parse(&with(v, "/detections/0/conf", json!(0.92))).unwrap();
    assert_ne!(changed.effective_id(), compact.effective_id());
    assert_eq!(
        parse(&design_example()).unwrap().effective_id(),
        "7f1c9a2e-5d1b-4b8e-9a51-0c2d7e4f9a10"
    );
}

#[test]
fn unknown_fields_are_kept() {
    let mut v = design_example();
    v["firmware"] = json!({"version": "1.2"});
    v["detections"][0]["module_id"] = json!("A-12-3");
    v["detections"][0]["media"]["thumb"] = json!("gs://bucket/t.jpg");
    let r = parse(&v).unwrap();
    assert_eq!(r.extra["firmware"]["version"], "1.2");
    assert_eq!(r.detections[0].extra["module_id"], "A-12-3");
    assert_eq!(serde_json::to_value(&r).unwrap(), v);
}

#[test]
fn unknown_labels_are_kept_as_other() {
    let r = parse(&with(
        design_example(),
        "/detections/0/class",
        json!("snail trail"),
    ))
    .unwrap();
    assert_eq!(r.detections[0].class, DefectClass::Other);
    assert_eq!(r.detections[0].label, "snail trail");
}

#[test]
fn closed_and_unclosed_rings_are_both_accepted() {
    let closed = json!([
        [49.407249, 26.984170],
        [49.407252, 26.984175],
        [49.407247, 26.984178],
        [49.407249, 26.984170]
    ]);
    let r = parse(&with(
        design_example(),
        "/detections/0/polygon_wgs84",
        closed,
    ))
    .unwrap();
    assert_eq!(r.detections[0].ring().len(), 3);
}

#[test]
fn malformed_json() {
    let p = parse_report(b"{\"site_id\": ", &Limits::default()).unwrap_err();
    assert_eq!(p.problems.len(), 1);
    assert_eq!(p.primary_kind(), ProblemKind::Malformed);
    assert!(
        p.problems[0]
            .to_string()
            .starts_with("(body): malformed JSON"),
        "{p}"
    );
    let p = parse_report(&[0xff, 0xfe, b'{'], &Limits::default()).unwrap_err();
    assert_eq!(p.primary_kind(), ProblemKind::Malformed);
    assert!(parse_report(b"[1,2]", &Limits::default()).is_err());
}

#[test]
fn non_finite_numbers() {
    // JSON has no NaN or Infinity; an overflowing literal is refused, not read as inf.
    let body = design_example().to_string().replace("0.91", "1e999");
    let p = parse_report(body.as_bytes(), &Limits::default()).unwrap_err();
    assert!(p.to_string().contains("number out of range"), "{p}");
    let body = design_example().to_string().replace("0.91", "NaN");
    assert!(parse_report(body.as_bytes(), &Limits::default()).is_err());
}

#[test]
fn body_size_limit() {
    let limits = Limits {
        max_body_bytes: 100,
        ..Limits::default()
    };
    let p = parse_report(design_example().to_string().as_bytes(), &limits).unwrap_err();
    assert_eq!(p.primary_kind(), ProblemKind::TooLarge);
}

#[test]
fn latitude_and_longitude_ranges() {
    rejects(
        &with(
            design_example(),
            "/detections/0/centroid_wgs84/0",
            json!(90.5),
        ),
        "/detections/0/centroid_wgs84/0",
        "latitude must be within [-90, 90]",
    );
    rejects(
        &with(
            design_example(),
            "/detections/0/centroid_wgs84/1",
            json!(-181),
        ),
        "/detections/0/centroid_wgs84/1",
        "longitude must be within [-180, 180]",
    );
    rejects(
        &with(
            design_example(),
            "/detections/0/polygon_wgs84/2/0",
            json!(-95),
        ),
        "/detections/0/polygon_wgs84/2/0",
        "latitude",
    );
    rejects(
        &with(
            design_example(),
            "/detections/0/centroid_wgs84",
            json!([49.4]),
        ),
        "/detections/0/centroid_wgs84",
        "pair",
    );
}

#[test]
fn confidence_range() {
    rejects(
        &with(design_example(), "/detections/0/conf", json!(1.01)),
        "/detections/0/conf",
        "must be within [0, 1]",
    );
    rejects(
        &with(design_example(), "/detections/0/conf", json!(-0.1)),
        "/detections/0/conf",
        "must be within [0, 1]",
    );
    rejects(
        &with(design_example(), "/detections/0/conf", json!("high")),
        "/detections/0/conf",
        "must be a number",
    );
}

#[test]
fn polygon_with_fewer_than_three_distinct_vertices() {
    let two = json!([
        [49.407249, 26.984170],
        [49.407252, 26.984175],
        [49.407249, 26.984170]
    ]);
    rejects(
        &with(design_example(), "/detections/0/polygon_wgs84", two),
        "/detections/0/polygon_wgs84",
        "at least 3 distinct vertices",
    );
}

#[test]
fn self_intersecting_polygon() {
    // A bow-tie around the centroid.
    let bowtie = json!([
        [49.407247, 26.984170],
        [49.407255, 26.984178],
        [49.407255, 26.984170],
        [49.407247, 26.984178]
    ]);
    rejects(
        &with(design_example(), "/detections/0/polygon_wgs84", bowtie),
        "/detections/0/polygon_wgs84",
        "self-intersecting",
    );
    // Collinear vertices (zero area) are degenerate.
    let line = json!([
        [49.407247, 26.984170],
        [49.407250, 26.984173],
        [49.407253, 26.984176]
    ]);
    rejects(
        &with(design_example(), "/detections/0/polygon_wgs84", line),
        "/detections/0/polygon_wgs84",
        "degenerate",
    );
}

#[test]
fn absurdly_large_polygon() {
    // About 111 m × 73 m: 8,100 m², over the 2,000 m² default.
    let big = json!([
        [49.4068, 26.9837],
        [49.4068, 26.9847],
        [49.4078, 26.9847],
        [49.4078, 26.9837]
    ]);
    let v = with(
        with(design_example(), "/detections/0/polygon_wgs84", big),
        "/detections/0/centroid_wgs84",
        json!([49.4073, 26.9842]),
    );
    rejects(
        &v,
        "/detections/0/polygon_wgs84",
        "more than the limit of 2000 m²",
    );
}

#[test]
fn centroid_far_from_its_polygon() {
    // 0.001° of latitude is about 111 m.
    rejects(
        &with(
            design_example(),
            "/detections/0/centroid_wgs84",
            json!([49.408251, 26.984173]),
        ),
        "/detections/0/centroid_wgs84",
        "from its polygon",
    );
    // 30 m away is within the 50 m default.
    assert!(parse(&with(
        design_example(),
        "/detections/0/centroid_wgs84",
        json!([49.40752, 26.984173])
    ))
    .is_ok());
}

#[test]
fn timestamps_must_be_rfc3339() {
    rejects(
        &with(design_example(), "/ts_utc", json!("2025-09-30 10:12")),
        "/ts_utc",
        "RFC 3339",
    );
    rejects(
        &with(design_example(), "/ts_utc", json!(1727691153)),
        "/ts_utc",
        "RFC 3339",
    );
    rejects(
        &with(
            design_example(),
            "/detections/0/captured_utc",
            json!("yesterday"),
        ),
        "/detections/0/captured_utc",
        "RFC 3339",
    );
    assert!(parse(&with(
        design_example(),
        "/ts_utc",
        json!("2025-09-30T12:12:33.250+02:00")
    ))
    .is_ok());
}

#[test]
fn duplicate_detection_ids() {
    let mut v = design_example();
    let d = v["detections"][0].clone();
    v["detections"].as_array_mut().unwrap().push(d);
    rejects(
        &v,
        "/detections/1/id",
        "duplicate detection id \"clu_012a\"",
    );
}

#[test]
fn required_fields_and_types() {
    let mut v = design_example();
    v.as_object_mut().unwrap().remove("site_id");
    rejects(&v, "/site_id", "is required");
    rejects(
        &with(design_example(), "/uav", json!(7)),
        "/uav",
        "must be a string",
    );
    rejects(
        &with(design_example(), "/site_id", json!("a/b")),
        "/site_id",
        "must not contain '/'",
    );
    rejects(
        &with(design_example(), "/detections", json!({})),
        "/detections",
        "must be an array",
    );
    rejects(
        &with(design_example(), "/detections/0/media", json!("x")),
        "/detections/0/media",
        "must be an object",
    );
    rejects(
        &with(design_example(), "/detections/0/observations", json!(0)),
        "/detections/0/observations",
        "≥ 1",
    );
    rejects(
        &with(design_example(), "/detections/0/temp_C", json!(5000)),
        "/detections/0/temp_C",
        "within [-100, 1000]",
    );
    let mut v = design_example();
    v["detections"][0].as_object_mut().unwrap().remove("conf");
    rejects(&v, "/detections/0/conf", "is required");
}

#[test]
fn configurable_count_limits() {
    let limits = Limits {
        max_detections: 2,
        max_polygon_vertices: 3,
        ..Limits::default()
    };
    let mut v = design_example();
    for i in 0..3 {
        let mut d = v["detections"][0].clone();
        d["id"] = json!(format!("d{i}"));
        v["detections"].as_array_mut().unwrap().push(d);
    }
    let p = parse_report(v.to_string().as_bytes(), &limits).unwrap_err();
    assert_eq!(
        p.problems[0].to_string(),
        "/detections: holds 4 detections, more than the limit of 2"
    );
    let closed = json!([
        [49.407249, 26.984170],
        [49.407252, 26.984175],
        [49.407247, 26.984178],
        [49.407249, 26.984170]
    ]);
    let v = with(design_example(), "/detections/0/polygon_wgs84", closed);
    let p = parse_report(v.to_string().as_bytes(), &limits).unwrap_err();
    assert!(p.problems[0]
        .to_string()
        .starts_with("/detections/0/polygon_wgs84: has 4 vertices"));
    // The defaults are the documented ones.
    let d = Limits::default();
    assert_eq!(
        (d.max_detections, d.max_polygon_vertices, d.max_body_bytes),
        (2_000, 256, 1 << 20)
    );
}

#[test]
fn every_problem_is_reported_not_just_the_first() {
    let mut v = design_example();
    v["ts_utc"] = json!("soon");
    v["detections"][0]["conf"] = json!(3);
    let mut d = v["detections"][0].clone();
    d["id"] = json!("second");
    d["centroid_wgs84"] = json!([100, 0]);
    v["detections"].as_array_mut().unwrap().push(d);
    let p = problems(&v);
    let pointers: Vec<&str> = p.iter().map(|m| m.split(": ").next().unwrap()).collect();
    assert_eq!(
        pointers,
        vec![
            "/ts_utc",
            "/detections/0/conf",
            "/detections/1/conf",
            "/detections/1/centroid_wgs84/0"
        ],
        "{p:#?}"
    );
}

#[test]
fn reference_temperature_and_irradiance_give_a_normalised_delta_t() {
    let mut v = design_example();
    v["detections"][0]["ref_temp_C"] = json!(42.4);
    // No irradiance: ΔT as measured.
    let r = parse(&v).unwrap();
    assert_eq!(r.delta_t_k(&r.detections[0]), Some(82.4 - 42.4));
    // The report's irradiance scales it to 1000 W/m²; a detection's own overrides it.
    v["irradiance_Wm2"] = json!(800.0);
    let r = parse(&v).unwrap();
    assert!((r.delta_t_k(&r.detections[0]).unwrap() - 40.0 * 1000.0 / 800.0).abs() < 1e-9);
    v["detections"][0]["irradiance_Wm2"] = json!(1000.0);
    let r = parse(&v).unwrap();
    assert!((r.delta_t_k(&r.detections[0]).unwrap() - 40.0).abs() < 1e-9);
    // Both round-trip as sent, and neither is an unknown field.
    assert_eq!(serde_json::to_value(&r).unwrap(), v);
    assert!(r.extra.is_empty() && r.detections[0].extra.is_empty());
    // Without a reference there is no ΔT.
    let r = parse(&design_example()).unwrap();
    assert_eq!(r.delta_t_k(&r.detections[0]), None);
}

#[test]
fn reference_temperature_and_irradiance_ranges() {
    let mut v = design_example();
    v["detections"][0]["ref_temp_C"] = json!(-500.0);
    rejects(&v, "/detections/0/ref_temp_C", "within [-100, 1000]");
    let mut v = design_example();
    v["irradiance_Wm2"] = json!(0.0);
    rejects(&v, "/irradiance_Wm2", "within (0, 1600]");
    let mut v = design_example();
    v["detections"][0]["irradiance_Wm2"] = json!("bright");
    rejects(&v, "/detections/0/irradiance_Wm2", "");
}

#[test]
fn media_links_are_urls_of_allowed_schemes_or_relative_paths() {
    for ok in [
        "gs://bucket/vid123_03456.jpg",
        "https://media.example.com/f/1.jpg?sig=a..b",
        "S3://bucket/key.tif",
        "flights/2025-09-30/f001.jpg",
        "gs://b/a\\b\\tc.jpg",
    ] {
        let v = with(design_example(), "/detections/0/media/rgb", json!(ok));
        assert!(parse(&v).is_ok(), "{ok}: {:?}", parse(&v).err());
    }
    for (bad, says) in [
        ("javascript:alert(1)", "scheme `javascript:` is not allowed"),
        ("JaVaScRiPt:alert(1)", "scheme `javascript:` is not allowed"),
        (
            "data:text/html,<script>x</script>",
            "scheme `data:` is not allowed",
        ),
        ("file:///etc/passwd", "scheme `file:` is not allowed"),
        ("https:evil", "must be https://host/path"),
        ("/etc/passwd", "not an absolute path"),
        ("../../etc/passwd", "`..` path segment"),
        ("https://h/a/%2e%2e/b", "`..` path segment"),
        ("flights\\..\\x", "must not contain a backslash"),
        ("https://h/a/%2e%2e/b?x", "`..` path segment"),
        // Found by the hostile probe: a leading space hid the scheme, a UNC path leaks
        // the clicking user's NTLM hash.
        (" javascript:alert(1)", "must not contain white space"),
        ("https://h/a b.jpg", "must not contain white space"),
        ("\\\\evil\\share\\x.jpg", "must not contain a backslash"),
    ] {
        let v = with(design_example(), "/detections/0/media/tiff", json!(bad));
        rejects(&v, "/detections/0/media/tiff", says);
    }
}

#[test]
fn huge_numbers_are_named_in_exponent_form() {
    // 1e308 once came back as 309 digits in the problem's message.
    let v = with(
        design_example(),
        "/detections/0/centroid_wgs84",
        json!([1e308, -2.5e300]),
    );
    rejects(
        &v,
        "/detections/0/centroid_wgs84/0",
        "latitude must be within [-90, 90], got 1e308",
    );
    rejects(&v, "/detections/0/centroid_wgs84/1", "got -2.5e300");
    let v = with(design_example(), "/detections/0/conf", json!(1.5));
    rejects(&v, "/detections/0/conf", "got 1.5");
}

#[test]
fn every_media_key_and_link_is_checked_and_xml_invalid_text_refused() {
    let media = |key: &str, link: &str| {
        let mut v = design_example();
        v["detections"][0]["media"][key] = json!(link);
        v
    };
    let v = media("thermal", "javascript:alert(1)");
    rejects(&v, "/detections/0/media/thermal", "scheme `javascript:`");
    let v = media("a b", "https://h/x.jpg");
    rejects(&v, "/detections/0/media/a b", "a media key is");
    let v = media("ir_raw", "s3://b/x.tif");
    let r = parse(&v).unwrap();
    assert_eq!(
        r.detections[0].media.as_ref().unwrap().extra["ir_raw"],
        "s3://b/x.tif"
    );
    for (pointer, text) in [
        ("/detections/0/class", "hotspot\u{FFFE}"),
        ("/detections/0/id", "d\u{FFFF}"),
        ("/site_id", "PV\u{FFFE}"),
    ] {
        let v = with(design_example(), pointer, json!(text));
        rejects(&v, pointer, "U+FFFE/U+FFFF");
    }
    let v = with(design_example(), "/ts_utc", json!("9999-12-31T23:59:59Z"));
    rejects(&v, "/ts_utc", "must be before 2100-01-01");
    let v = with(design_example(), "/ts_utc", json!("1970-01-01T00:00:00Z"));
    assert!(parse(&v).is_ok());
}

/// A valid value of each contract type, made from the table alone.
fn wire_value(ty: pvfleet_core::wire::WireType) -> Value {
    use pvfleet_core::wire::{WireType, DETECTION_FIELDS};
    let square = json!([
        [48.0, 11.0],
        [48.0, 11.00001],
        [48.00001, 11.00001],
        [48.00001, 11.0]
    ]);
    match ty {
        WireType::Text => json!("x-1"),
        WireType::Timestamp => json!("2026-06-01T10:00:00Z"),
        WireType::Number(b) => json!(b.max),
        WireType::Count(n) => json!(n),
        WireType::Integer(_, max) => json!(max),
        WireType::Conditions => Value::Object(
            pvfleet_core::wire::CONDITIONS_FIELDS
                .iter()
                .map(|f| (f.name.to_string(), wire_value(f.ty)))
                .collect(),
        ),
        WireType::Position => json!([48.000005, 11.000005]),
        WireType::Polygon => square,
        WireType::Polygons => json!([square]),
        WireType::Media => json!({"rgb": "https://example.org/f.jpg"}),
        WireType::Detections => json!([Value::Object(
            DETECTION_FIELDS
                .iter()
                .map(|f| (f.name.to_string(), wire_value(f.ty)))
                .collect()
        )]),
    }
}

/// The contract's tables are the parser's: a report with every field they list parses
/// with nothing left over as unknown, writes back exactly those fields, and each field the
/// table calls required is refused by name when missing (and each optional one is not).
#[test]
fn the_wire_tables_are_what_the_parser_reads() {
    use pvfleet_core::wire::{DETECTION_FIELDS, REPORT_FIELDS};
    let mut full = Value::Object(
        REPORT_FIELDS
            .iter()
            .map(|f| (f.name.to_string(), wire_value(f.ty)))
            .collect(),
    );
    full["site_id"] = json!("S1");
    let r = parse(&full).unwrap();
    assert!(r.extra.is_empty(), "{:?}", r.extra);
    assert!(
        r.detections[0].extra.is_empty(),
        "{:?}",
        r.detections[0].extra
    );
    let back = serde_json::to_value(&r).unwrap();
    let keys = |v: &Value| {
        let mut k: Vec<String> = v.as_object().unwrap().keys().cloned().collect();
        k.sort();
        k
    };
    let names = |t: &[pvfleet_core::wire::WireField]| {
        let mut n: Vec<String> = t.iter().map(|f| f.name.to_string()).collect();
        n.sort();
        n
    };
    assert_eq!(keys(&back), names(REPORT_FIELDS));
    assert_eq!(keys(&back["detections"][0]), names(DETECTION_FIELDS));
    let conditions = pvfleet_core::wire::CONDITIONS_FIELDS;
    assert_eq!(keys(&back["conditions"]), names(conditions));
    assert_eq!(
        keys(&back["detections"][0]["conditions"]),
        names(conditions)
    );
    assert!(r.conditions.as_ref().unwrap().extra.is_empty());
    for (table, at) in [(REPORT_FIELDS, ""), (DETECTION_FIELDS, "/detections/0")] {
        for f in table {
            let mut v = full.clone();
            v.pointer_mut(if at.is_empty() { "" } else { at })
                .unwrap()
                .as_object_mut()
                .unwrap()
                .remove(f.name);
            // frames_seen and frames_covering go together: one alone is refused either way.
            if f.name.starts_with("frames_") {
                continue;
            }
            match parse(&v) {
                Ok(_) => assert!(!f.required, "{at}/{} is required", f.name),
                Err(p) => {
                    assert!(f.required, "{at}/{} is optional: {p:?}", f.name);
                    assert!(
                        p.iter().any(|m| m.contains(f.name)),
                        "{at}/{}: {p:?}",
                        f.name
                    );
                }
            }
        }
    }
}

/// Capture conditions (an extension of v1): bounded, named by pointer when wrong, unknown
/// keys kept, and the measured irradiance normalises ΔT where no `irradiance_Wm2` is given
/// (the detection's conditions before the report's).
#[test]
fn capture_conditions_are_checked_kept_and_normalise_delta_t() {
    let mut v = design_example();
    v["detections"][0]["ref_temp_C"] = json!(42.4);
    v["conditions"] =
        json!({"irradiance_poa_w_m2": 800.0, "wind_m_s": 3.5, "cloud_okta": 1, "station": "met-2"});
    let r = parse(&v).unwrap();
    let c = r.conditions.as_ref().unwrap();
    assert_eq!(
        (c.irradiance_poa_w_m2, c.wind_m_s, c.cloud_okta),
        (Some(800.0), Some(3.5), Some(1))
    );
    assert_eq!(c.extra["station"], "met-2");
    let d = &r.detections[0];
    // 40 K at 800 W/m² is 50 K at 1000 W/m².
    assert!((r.delta_t_k(d).unwrap() - 50.0).abs() < 1e-9);
    // The detection's own conditions win over the report's, and irradiance_Wm2 over both.
    v["detections"][0]["conditions"] = json!({"irradiance_poa_w_m2": 1000.0});
    let r = parse(&v).unwrap();
    assert!((r.delta_t_k(&r.detections[0]).unwrap() - 40.0).abs() < 1e-9);
    v["detections"][0]["irradiance_Wm2"] = json!(500.0);
    let r = parse(&v).unwrap();
    assert!((r.delta_t_k(&r.detections[0]).unwrap() - 80.0).abs() < 1e-9);
    // Written back as sent.
    let back = serde_json::to_value(&r).unwrap();
    assert_eq!(back["conditions"]["station"], "met-2");
    assert_eq!(
        back["detections"][0]["conditions"]["irradiance_poa_w_m2"],
        1000.0
    );
    // Each bad value is named.
    for (pointer, bad, text) in [
        ("/conditions/cloud_okta", json!(9), "okta"),
        ("/conditions/cloud_okta", json!(1.5), "okta"),
        ("/conditions/wind_m_s", json!(-1), "within [0, 60]"),
        ("/conditions/irradiance_poa_w_m2", json!(0), "(0, 1600]"),
        ("/conditions/ambient_c", json!("hot"), "number"),
        (
            "/detections/0/conditions/module_temp_c",
            json!(2000),
            "within",
        ),
    ] {
        let mut w = design_example();
        w["conditions"] = json!({});
        w["detections"][0]["conditions"] = json!({});
        let (parent, key) = pointer.rsplit_once('/').unwrap();
        w.pointer_mut(parent).unwrap()[key] = bad;
        rejects(&w, pointer, text);
    }
    let mut w = design_example();
    w["conditions"] = json!([800]);
    rejects(&w, "/conditions", "object");
}
