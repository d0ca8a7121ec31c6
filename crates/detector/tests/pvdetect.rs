//! `pvdetect run` as a user runs it: rendered 16-bit TIFF frames (centi-kelvin), a pose log
//! and a GeoJSON layout in a folder; the reports land in the outbox, with the hot spot
//! where the truth is; bad input is one readable line and a non-zero exit.

use pvfleet_core::geodesy::{haversine_m, LatLon, LocalFrame};
use pvfleet_core::layout::ModuleLayout;
use pvfleet_detector::camera::{Intrinsics, Pose};
use pvfleet_detector::frames::{write_tiff16, POSE_ACCURACY_COLUMN, POSE_COLUMNS};
use pvfleet_detector::outbox::{Outbox, OutboxLimits};
use pvfleet_detector::radiometry::Radiometry;
use pvfleet_detector::synth::{module_column, render, HotPatch, SceneTruth};
use std::process::Command;

#[test]
fn frames_in_a_folder_become_reports_in_the_outbox() {
    let dir = std::env::temp_dir().join(format!("pvdetect-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("frames")).unwrap();
    let origin = LatLon::new(49.4072, 26.9841);
    let f = LocalFrame::new(origin);
    let modules = module_column(origin, 3, 0.0, "M");
    let features: Vec<serde_json::Value> = modules
        .iter()
        .map(|m| {
            let mut ring: Vec<[f64; 2]> = m.ring.iter().map(|p| [p.lon_deg, p.lat_deg]).collect();
            ring.push(ring[0]);
            serde_json::json!({"type": "Feature", "properties": {"module_id": m.id},
                               "geometry": {"type": "Polygon", "coordinates": [ring]}})
        })
        .collect();
    std::fs::write(
        dir.join("layout.geojson"),
        serde_json::json!({"type": "FeatureCollection", "features": features}).to_string(),
    )
    .unwrap();
    let truth = f.to_geo((0.2, 2.9));
    let scene = SceneTruth {
        layout: ModuleLayout::new(modules).unwrap(),
        module_c: 42.0,
        ground_c: 28.0,
        hot: vec![HotPatch {
            centre: truth,
            radius_m: 0.15,
            temp_c: 67.0,
        }],
    };
    let cam = Intrinsics::ideal(160, 128, 13.5, 48.0);
    let mut poses = format!("{POSE_COLUMNS}\n");
    for k in 0..8 {
        let at = f.to_geo((0.0, 1.0 + 0.5 * k as f64));
        let pose = Pose::nadir(at, 320.0, 8.0);
        let raw = render(&cam, &pose, &scene, &Radiometry::CentiKelvin);
        let name = format!("f{k:03}.tif");
        write_tiff16(&dir.join("frames").join(&name), 160, 128, &raw).unwrap();
        poses.push_str(&format!(
            "{name},2026-06-01T09:00:{:02}Z,{},{},328,8,0,0,0,-90,0,0\n",
            k, at.lat_deg, at.lon_deg
        ));
    }
    std::fs::write(dir.join("poses.csv"), poses).unwrap();
    // `pvdetect run` over the frames with the pose log `poses` into the outbox `outbox`
    // (both in `dir`).
    let run_with = |poses: &str, outbox: &str, extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_pvdetect"))
            .args(["run", "--frames"])
            .arg(dir.join("frames"))
            .arg("--poses")
            .arg(dir.join(poses))
            .arg("--layout")
            .arg(dir.join("layout.geojson"))
            .args([
                "--site",
                "S1",
                "--uav",
                "U1",
                "--flight",
                "U1-f9",
                "--camera",
                "160x128:13.5:48",
            ])
            .arg("--outbox")
            .arg(dir.join(outbox))
            .args(extra)
            .output()
            .unwrap()
    };
    let run = |extra: &[&str]| run_with("poses.csv", "outbox", extra);
    let out = run(&[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line = String::from_utf8_lossy(&out.stdout);
    assert!(
        line.starts_with("8 frames,") && line.contains("1 detections in 1 reports"),
        "{line}"
    );
    let ob = Outbox::open(dir.join("outbox"), OutboxLimits::default()).unwrap();
    let pending = ob.pending().unwrap();
    assert_eq!(pending.len(), 1);
    let report = pvfleet_core::report::parse_report(&pending[0].body, &Default::default()).unwrap();
    assert_eq!(report.detections.len(), 1);
    let d = &report.detections[0];
    assert!(
        haversine_m(d.centroid, truth) < 0.1,
        "{} m off",
        haversine_m(d.centroid, truth)
    );
    assert!((d.temp_c.unwrap() - 67.0).abs() < 0.5);
    // No receiver error given: the report states none (the site's default applies).
    assert_eq!(d.pos_sigma_m, None);
    // The same flight with the pose log's accuracy column (RTK lost: 1.5 m): the detection
    // states its position error.
    let log = std::fs::read_to_string(dir.join("poses.csv")).unwrap();
    let mut with_accuracy = String::new();
    for (i, line) in log.lines().enumerate() {
        let extra = if i == 0 {
            format!(",{POSE_ACCURACY_COLUMN}")
        } else {
            ",1.5".into()
        };
        with_accuracy.push_str(&format!("{line}{extra}\n"));
    }
    std::fs::write(dir.join("poses-accuracy.csv"), with_accuracy).unwrap();
    let out = run_with("poses-accuracy.csv", "outbox-accuracy", &[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let pending = Outbox::open(dir.join("outbox-accuracy"), OutboxLimits::default())
        .unwrap()
        .pending()
        .unwrap();
    let stated = pvfleet_core::report::parse_report(&pending[0].body, &Default::default())
        .unwrap()
        .detections[0]
        .pos_sigma_m
        .expect("stated");
    assert!(stated > 1.5 && stated < 1.52, "{stated}");
    // Bad input: one readable line, a non-zero exit, nothing new in the outbox.
    let out = run(&["--radiometry", "planck:1,2"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.starts_with("pvdetect: --radiometry") && err.lines().count() == 1,
        "{err}"
    );
    assert_eq!(
        Outbox::open(dir.join("outbox"), OutboxLimits::default())
            .unwrap()
            .len(),
        1
    );
    for (flag, bad) in [
        ("--attitude-sigma-deg", "0"),
        ("--attitude-sigma-deg", "-1"),
        ("--attitude-sigma-deg", "NaN"),
        ("--attitude-sigma-deg", "45"),
        ("--gnss-sigma-m", "0"),
        ("--gnss-sigma-m", "-0.5"),
        ("--gnss-sigma-m", "inf"),
        ("--gnss-sigma-m", "51"),
    ] {
        let out = run(&[flag, bad]);
        assert!(!out.status.success(), "{flag} {bad}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.starts_with(&format!("pvdetect: {flag}")) && err.lines().count() == 1,
            "{flag} {bad}: {err}"
        );
    }
    assert_eq!(
        Outbox::open(dir.join("outbox"), OutboxLimits::default())
            .unwrap()
            .len(),
        1
    );
    // --publish with nobody listening: the run's reports wait in the outbox (nothing is
    // lost), and the command says so and fails.
    let closed = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    for url in [format!("http://{closed}"), format!("mqtt://{closed}")] {
        let out = run(&["--publish", &url, "--token", "pvf_x_y", "--timeout-s", "1"]);
        assert!(!out.status.success(), "{url}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("queued") && err.lines().count() == 1, "{err}");
    }
    let out = run(&["--publish", "ftp://example.invalid"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--url must be http(s)"), "{err}");
    assert_eq!(
        Outbox::open(dir.join("outbox"), OutboxLimits::default())
            .unwrap()
            .len(),
        1,
        "the same flight queued again is the same report, held once"
    );
    // The fusion detector behind the same command, with RGB frames (240 × 192, registered
    // by a homography that halves and shifts them onto the thermal grid).
    std::fs::create_dir_all(dir.join("rgb")).unwrap();
    let rgb: Vec<u8> = (0..240 * 192 * 3).map(|i| (40 + i % 7 * 9) as u8).collect();
    for k in 0..8 {
        pvfleet_detector::frames::write_tiff_rgb8(
            &dir.join("rgb").join(format!("f{k:03}.tif")),
            240,
            192,
            &rgb,
        )
        .unwrap();
    }
    let weights = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../models/fusion/model.safetensors"
    );
    let h = "0.6667,0,0,0,0.6667,0,0,0,1";
    let out = run(&[
        "--detector",
        "fusion",
        "--weights",
        weights,
        "--rgb-frames",
        dir.join("rgb").to_str().unwrap(),
        "--rgb-homography",
        h,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // (The model is scored on the simulator's frames elsewhere; this scene's flat RGB and
    // round hot patch are not what it was trained on, so only the wiring is checked here.)
    let line = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(line.starts_with("8 frames,"), "{line}");
    let queued = Outbox::open(dir.join("outbox"), OutboxLimits::default())
        .unwrap()
        .len();
    // Its bad input: one line each, nothing queued.
    let missing = dir.join("none.safetensors");
    for (args, says) in [
        (vec!["--detector", "yolo"], "--detector \"yolo\""),
        (
            vec![
                "--detector",
                "fusion",
                "--weights",
                missing.to_str().unwrap(),
            ],
            "none.safetensors",
        ),
        (
            vec![
                "--detector",
                "fusion",
                "--variant",
                "both",
                "--weights",
                weights,
            ],
            "variant \"both\"",
        ),
        (
            vec!["--rgb-frames", dir.join("rgb").to_str().unwrap()],
            "needs --rgb-homography",
        ),
        (
            vec![
                "--rgb-frames",
                dir.join("rgb").to_str().unwrap(),
                "--rgb-homography",
                "1,0,0",
            ],
            "9 numbers",
        ),
    ] {
        let out = run(&args);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(says) && err.lines().count() == 1,
            "{args:?}: {err}"
        );
    }
    assert_eq!(
        Outbox::open(dir.join("outbox"), OutboxLimits::default())
            .unwrap()
            .len(),
        queued,
        "bad input queues nothing"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn temps_writes_a_flir_files_temperatures_and_says_what_it_used() {
    let dir = std::env::temp_dir().join(format!("pvdetect-temps-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let data =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/flir-duo-pro-r");
    let temps = |file: &std::path::Path, extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_pvdetect"))
            .arg("temps")
            .arg(file)
            .arg("--csv")
            .arg(dir.join("t.csv"))
            .args(extra)
            .output()
            .unwrap()
    };
    let out = temps(&data.join("frame_000000.fff"), &["--every", "8"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let said = String::from_utf8_lossy(&out.stderr);
    for part in [
        "camera: Duo Pro R",
        "planck: R1 364058",
        "emissivity 0.9399",
        "distance 50.00 m",
        "gps: 53.4489064",
    ] {
        assert!(said.contains(part), "no {part:?} in {said}");
    }
    // The CSV is flirpy's grid: the same pixels and counts, °C within 0.01.
    let ours = std::fs::read_to_string(dir.join("t.csv")).unwrap();
    let theirs = std::fs::read_to_string(data.join("flirpy_reference_every8px.csv")).unwrap();
    assert_eq!(ours.lines().count(), theirs.lines().count());
    assert_eq!(
        ours.lines().next(),
        theirs.lines().next(),
        "the same header"
    );
    for (a, b) in ours.lines().zip(theirs.lines()).skip(1) {
        let (a, b): (Vec<&str>, Vec<&str>) = (a.split(',').collect(), b.split(',').collect());
        assert_eq!(a[..3], b[..3]);
        let (x, y): (f64, f64) = (a[3].parse().unwrap(), b[3].parse().unwrap());
        assert!((x - y).abs() < 0.01, "{a:?} {b:?}");
    }
    // Bad files: one readable line, a non-zero exit.
    std::fs::write(
        dir.join("cut.fff"),
        &std::fs::read(data.join("frame_000000.fff")).unwrap()[..5000],
    )
    .unwrap();
    std::fs::write(
        dir.join("plain.jpg"),
        include_bytes!("fixtures/preview_8x8.jpg"),
    )
    .unwrap();
    for (file, why) in [
        ("cut.fff", "truncated"),
        ("plain.jpg", "not radiometric"),
        ("missing.fff", "No such file"),
    ] {
        let out = temps(&dir.join(file), &[]);
        assert!(!out.status.success(), "{file}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.starts_with("pvdetect: ") && err.contains(why) && err.lines().count() == 1,
            "{file}: {err}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_folder_of_flir_files_runs_without_a_pose_log() {
    let dir = std::env::temp_dir().join(format!("pvdetect-flir-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("frames")).unwrap();
    let data =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/flir-duo-pro-r");
    let fff = std::fs::read(data.join("frame_000000.fff")).unwrap();
    // The same frame as an FFF file and as a radiometric JPEG.
    std::fs::write(dir.join("frames/a.fff"), &fff).unwrap();
    let jpeg =
        pvfleet_detector::flir::radiometric_jpeg(include_bytes!("fixtures/preview_8x8.jpg"), &fff)
            .unwrap();
    std::fs::write(dir.join("frames/b.jpg"), jpeg).unwrap();
    // A module under the camera's GPS position (the frame's scene is featureless).
    let at = LatLon::new(53.448_906_4, -2.815_026_2);
    let f = LocalFrame::new(at);
    let ring: Vec<[f64; 2]> = [
        (-1.0, -0.5),
        (1.0, -0.5),
        (1.0, 0.5),
        (-1.0, 0.5),
        (-1.0, -0.5),
    ]
    .iter()
    .map(|&p| {
        let g = f.to_geo(p);
        [g.lon_deg, g.lat_deg]
    })
    .collect();
    std::fs::write(
        dir.join("layout.geojson"),
        serde_json::json!({"type": "FeatureCollection", "features": [{"type": "Feature",
            "properties": {"module_id": "M1"}, "geometry": {"type": "Polygon", "coordinates": [ring]}}]})
        .to_string(),
    )
    .unwrap();
    let run = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_pvdetect"))
            .args(["run", "--frames"])
            .arg(dir.join("frames"))
            .arg("--layout")
            .arg(dir.join("layout.geojson"))
            .args([
                "--site",
                "S1",
                "--uav",
                "U1",
                "--flight",
                "duo-1",
                "--camera",
                "640x512:13:17",
            ])
            .arg("--outbox")
            .arg(dir.join("outbox"))
            .args(extra)
            .output()
            .unwrap()
    };
    let out = run(&["--altitude-agl", "40"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line = String::from_utf8_lossy(&out.stdout);
    assert!(line.starts_with("2 frames, 0 hot spots"), "{line}");
    // Without the height above the modules, or in a folder of no FLIR file: one line.
    let out = run(&[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("--altitude-agl") && err.lines().count() == 1,
        "{err}"
    );
    std::fs::create_dir_all(dir.join("empty")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_pvdetect"))
        .args(["run", "--frames"])
        .arg(dir.join("empty"))
        .arg("--layout")
        .arg(dir.join("layout.geojson"))
        .args([
            "--site",
            "S1",
            "--uav",
            "U1",
            "--flight",
            "x",
            "--altitude-agl",
            "40",
        ])
        .arg("--outbox")
        .arg(dir.join("outbox"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no FLIR files") && err.lines().count() == 1,
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
