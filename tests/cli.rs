//! `pvfleet consolidate` as a user runs it: the real binary on real files.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn pvfleet(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pvfleet"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("the pvfleet binary runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn samples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/reports")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn consolidates_the_sample_reports_into_geojson_and_kml() {
    let out = tempfile::tempdir().unwrap();
    let (g, k) = (out.path().join("d.geojson"), out.path().join("d.kml"));
    let o = pvfleet(&[
        "consolidate",
        s(&samples()),
        "--geojson",
        s(&g),
        "--kml",
        s(&k),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    let line = text(&o.stdout);
    // The summary counts what the files hold.
    let reports: Vec<Value> = std::fs::read_dir(samples())
        .unwrap()
        .map(|e| serde_json::from_slice(&std::fs::read(e.unwrap().path()).unwrap()).unwrap())
        .collect();
    let detections: usize = reports
        .iter()
        .map(|r| r["detections"].as_array().unwrap().len())
        .sum();
    assert!(
        line.starts_with(&format!(
            "{} reports, {detections} observations, ",
            reports.len()
        )),
        "{line}"
    );
    let geojson: Value = serde_json::from_slice(&std::fs::read(&g).unwrap()).unwrap();
    let features = geojson["features"].as_array().unwrap();
    assert!(
        line.contains(&format!(", {} defects ", features.len())),
        "{line}"
    );
    // Consolidation removed duplicates: fewer defects than observations.
    assert!(features.len() < detections);
    let observed: u64 = features
        .iter()
        .map(|f| f["properties"]["observations"].as_u64().unwrap())
        .sum();
    assert_eq!(
        observed as usize, detections,
        "every observation lands in exactly one defect"
    );
    assert!(features
        .iter()
        .all(|f| f["properties"]["site_id"] == "PV-PLANT-08"));
    // The sample reports carry no coverage: a defect one flight saw is unconfirmed (no
    // guess), one that several flights saw leans real.
    for f in features {
        let p = &f["properties"];
        let seen = p["flights_seen"].as_u64().unwrap();
        assert_eq!(p["flights_covering"].as_u64().unwrap(), seen, "{p}");
        match seen {
            1 => assert_eq!(
                (p["evidence_state"].as_str(), &p["p_real"]),
                (Some("unconfirmed"), &Value::Null),
                "{p}"
            ),
            _ => assert!(
                matches!(p["evidence_state"].as_str(), Some("probable" | "confirmed")),
                "{p}"
            ),
        }
    }
    let kml = std::fs::read_to_string(&k).unwrap();
    assert_eq!(kml.matches("<Placemark ").count(), features.len());
}

#[test]
fn output_does_not_depend_on_input_order() {
    let out = tempfile::tempdir().unwrap();
    let mut files: Vec<PathBuf> = std::fs::read_dir(samples())
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    let (a, b) = (out.path().join("a.geojson"), out.path().join("b.geojson"));
    let mut args = vec!["consolidate".to_string()];
    args.extend(files.iter().map(|p| s(p).to_string()));
    args.extend(["--geojson".into(), s(&a).into()]);
    assert!(
        pvfleet(&args.iter().map(String::as_str).collect::<Vec<_>>())
            .status
            .success()
    );
    let mut rev = vec!["consolidate".to_string()];
    rev.extend(files.iter().rev().map(|p| s(p).to_string()));
    rev.extend(["--geojson".into(), s(&b).into()]);
    assert!(pvfleet(&rev.iter().map(String::as_str).collect::<Vec<_>>())
        .status
        .success());
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn an_invalid_report_fails_with_one_line_per_file_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let good = samples().join("M300-01_2025-09-30-a.json");
    std::fs::copy(&good, dir.path().join("good.json")).unwrap();
    let mut bad: Value = serde_json::from_slice(&std::fs::read(&good).unwrap()).unwrap();
    bad["report_id"] = "other".into();
    bad["detections"][2]["conf"] = 1.7.into();
    std::fs::write(dir.path().join("bad.json"), bad.to_string()).unwrap();
    let g = dir.path().join("out.geojson");
    let o = pvfleet(&["consolidate", s(dir.path()), "--geojson", s(&g)]);
    assert!(!o.status.success());
    let err = text(&o.stderr);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.starts_with("error: 1 of 2 report files are invalid, nothing written"),
        "{err}"
    );
    assert!(
        err.contains(
            "bad.json: report rejected: /detections/2/conf: must be within [0, 1], got 1.7"
        ),
        "{err}"
    );
    assert!(!g.exists(), "nothing half written");
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        2,
        "no temporary files left"
    );
    // --skip-invalid goes on without it.
    let o = pvfleet(&[
        "consolidate",
        s(dir.path()),
        "--geojson",
        s(&g),
        "--skip-invalid",
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(text(&o.stdout).contains("1 invalid files skipped"));
    assert!(g.exists());
}

#[test]
fn a_replayed_report_counts_once_and_a_changed_replay_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let good = samples().join("M300-02_2025-09-30-b.json");
    std::fs::copy(&good, dir.path().join("a.json")).unwrap();
    std::fs::copy(&good, dir.path().join("b.json")).unwrap();
    let o = pvfleet(&["consolidate", s(dir.path())]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(
        text(&o.stdout).starts_with("1 reports,"),
        "{}",
        text(&o.stdout)
    );
    assert!(text(&o.stdout).contains("1 duplicate files ignored"));
    let mut changed: Value = serde_json::from_slice(&std::fs::read(&good).unwrap()).unwrap();
    changed["detections"][0]["conf"] = 0.12.into();
    std::fs::write(dir.path().join("b.json"), changed.to_string()).unwrap();
    let o = pvfleet(&["consolidate", s(dir.path())]);
    assert!(!o.status.success());
    assert!(
        text(&o.stderr).contains("with different content"),
        "{}",
        text(&o.stderr)
    );
}

#[test]
fn bad_arguments_are_one_readable_line() {
    let o = pvfleet(&["consolidate", s(&samples()), "--eps-m", "0"]);
    assert!(!o.status.success());
    assert_eq!(
        text(&o.stderr).trim(),
        "error: eps_m must be within [0.01, 100000] metres, got 0"
    );
    let o = pvfleet(&["consolidate", "/nonexistent/reports"]);
    assert!(!o.status.success());
    assert_eq!(
        text(&o.stderr).trim(),
        "error: /nonexistent/reports does not exist"
    );
    let o = pvfleet(&["consolidate", "Cargo.toml"]);
    assert!(!o.status.success());
    assert!(
        text(&o.stderr).contains("malformed JSON"),
        "{}",
        text(&o.stderr)
    );
}

#[test]
fn the_demo_runs_on_embedded_defaults_and_scores_against_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("demo");
    let args = [
        "demo",
        "--exit",
        "--data-dir",
        s(&data),
        "--listen",
        "127.0.0.1:0",
        "--mqtt-listen",
        "127.0.0.1:0",
        "--modules",
        "800",
        "--uavs",
        "2",
        "--flights",
        "1",
    ];
    let out = pvfleet(&args);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", text(&out.stderr));
    assert!(
        data.join("demo.db").exists(),
        "the embedded store is a file"
    );
    let row = |name: &str| {
        stdout
            .lines()
            .find(|l| l.trim_start().starts_with(name))
            .unwrap_or_else(|| panic!("no {name:?} row in\n{stdout}"))
            .to_string()
    };
    // Reports went over both transports, into the embedded store, and were scored.
    let sent = row("detections sent after onboard de-duplication");
    assert!(sent.contains("HTTP") && !sent.contains(" 0 MQTT"), "{sent}");
    let recall: f64 = row("unique-defect recall")
        .split_whitespace()
        .nth(2)
        .unwrap()
        .parse()
        .unwrap();
    assert!(recall > 0.5, "{recall}");
    assert!(stdout.contains("/api/v1/sites/SIM-5MW/map.svg?access_token=pvf_"));
    // A second demo starts afresh in the same directory.
    let again = pvfleet(&args);
    assert!(again.status.success(), "{}", text(&again.stderr));
    assert_eq!(
        row("unique defects listed by the service"),
        text(&again.stdout)
            .lines()
            .find(|l| l
                .trim_start()
                .starts_with("unique defects listed by the service"))
            .unwrap()
    );
}
