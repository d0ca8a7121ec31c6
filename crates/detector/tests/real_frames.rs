//! Palette-rendered real frames (examples/rentadrone-thermal/, twelve DJI frames of PV
//! plants in a white-hot palette, no radiometry, no ground truth): each decodes, its palette
//! is recognised from its colours, and the screening's hot spots are those docs/EVALUATION.md
//! and the drawn frames in docs/img/real-frames/ show (regenerate them with the command in
//! docs/EVALUATION.md, "Real palette frames", when this fails after a change).

use pvfleet_detector::palette::Palette;
use pvfleet_detector::relative::{self, ScreenSettings};
use std::path::PathBuf;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
fn the_real_frames_read_as_white_hot_and_screen_as_documented() {
    let dir = root().join("examples/rentadrone-thermal");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "jpg"))
        .collect();
    files.sort();
    assert_eq!(files.len(), 12);
    let mut csv = format!("{}\n", relative::CSV_HEADER);
    for path in &files {
        let (w, h, rgb) = relative::decode_jpeg(&std::fs::read(path).unwrap()).unwrap();
        assert_eq!((w, h), (640, 512), "{}", path.display());
        let f = relative::read_relative(w, h, &rgb, None, (20.0, 60.0)).unwrap();
        assert_eq!(f.palette, Palette::WhiteHot, "{}", path.display());
        assert!(f.mean_error < 3.0, "{}: {}", path.display(), f.mean_error);
        let spots = relative::screen(&f, &ScreenSettings::default());
        let name = path.file_name().unwrap().to_string_lossy();
        csv.push_str(&relative::csv_rows(&name, &f, &spots));
    }
    let committed =
        std::fs::read_to_string(root().join("docs/img/real-frames/hot-spots.csv")).unwrap();
    assert!(
        committed == csv,
        "docs/img/real-frames/hot-spots.csv is stale: regenerate it (docs/EVALUATION.md, \"Real palette frames\")"
    );
}
