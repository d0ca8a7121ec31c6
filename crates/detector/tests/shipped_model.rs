//! The shipped fusion weights (`models/fusion/model.safetensors`, made by `pvdetect train
//! --config models/fusion.toml --out models/fusion`) load and detect: scored on test-split
//! frames they stay above a floor set well under the figure docs/FUSION.md reports, so a
//! change that breaks the model, its decoding or the data it was trained on fails here.

use burn::prelude::Device;
use pvfleet_detector::eval::evaluate;
use pvfleet_detector::fusion::Variant;
use pvfleet_detector::model::load;
use pvfleet_detector::train::TrainConfig;
use std::path::Path;

/// Floors at about half of what the shipped weights score on these 40 frames (mAP@0.5
/// 0.577, recall 0.630 when committed; the 300-frame figures are in docs/FUSION.md).
const MAP50_FLOOR: f64 = 0.3;
const RECALL_FLOOR: f64 = 0.3;

#[test]
fn the_shipped_weights_detect_defects_on_the_test_split() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    let cfg = TrainConfig::from_toml(&std::fs::read_to_string(models.join("fusion.toml")).unwrap())
        .unwrap();
    let net = load(&models.join("fusion/model.safetensors"), &Device::flex()).unwrap();
    let s = evaluate(
        &net,
        &cfg.dataset().unwrap(),
        (Variant::Fusion, false),
        40,
        0.3,
    );
    assert_eq!(s.frames, 40);
    assert!(s.truths > 10, "{s:?}");
    assert!(
        s.map50 > MAP50_FLOOR,
        "mAP@0.5 {} (floor {MAP50_FLOOR})",
        s.map50
    );
    assert!(
        s.recall > RECALL_FLOOR,
        "recall {} (floor {RECALL_FLOOR})",
        s.recall
    );
}
