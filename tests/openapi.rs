//! The committed `openapi/openapi.json` is the service's description, byte for byte:
//! regenerate it with `cargo run -- openapi > openapi/openapi.json` after an API change.

#[test]
fn the_committed_spec_matches_the_code() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json");
    let committed = std::fs::read_to_string(path).unwrap_or_default();
    let generated = pvfleet::api::openapi::spec_json();
    assert!(
        committed == generated,
        "openapi/openapi.json drifted from the code: run `cargo run -- openapi > openapi/openapi.json` and review the diff"
    );
}

#[test]
fn every_route_is_described() {
    let spec: serde_json::Value =
        serde_json::from_str(&pvfleet::api::openapi::spec_json()).unwrap();
    let paths = spec["paths"].as_object().unwrap();
    let src = include_str!("../src/api/mod.rs");
    // Every `.route("...")` of the router appears in the spec.
    for line in src.lines() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix(".route(\"") {
            let path = rest.split('"').next().unwrap();
            assert!(
                paths.contains_key(path),
                "{path} is routed but not in the spec"
            );
        }
    }
    for route in src.split(".route(\n").skip(1) {
        let path = route
            .trim()
            .trim_start_matches('"')
            .split('"')
            .next()
            .unwrap();
        assert!(
            paths.contains_key(path),
            "{path} is routed but not in the spec"
        );
    }
    for (p, ops) in paths {
        for (method, op) in ops.as_object().unwrap() {
            assert!(
                op["responses"].as_object().is_some_and(|r| !r.is_empty()),
                "{method} {p} has no responses"
            );
        }
    }
}
