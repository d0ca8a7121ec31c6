//! The fusion detector's weights and what its output means, all that onboard inference
//! needs of the model: [`load`] reads SafeTensors weights into a [`FusionNet`], [`decode`]
//! turns the network's heatmap peaks into boxes. Training ([`crate::train`]) and scoring
//! ([`crate::eval`]) build on it; it needs neither.

use crate::fusion::{FusionNet, STRIDE};
use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use std::path::{Path, PathBuf};

/// Weights that could not be read.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct ModelError {
    /// The weights file.
    pub path: PathBuf,
    /// What went wrong.
    pub message: String,
}

/// Where a run keeps its weights and progress.
pub fn weights_path(dir: &Path) -> PathBuf {
    dir.join("model.safetensors")
}

/// Loads weights into a fresh network on `dev`.
pub fn load(path: &Path, dev: &Device) -> Result<FusionNet, ModelError> {
    let mut net = FusionNet::new(dev);
    let mut store = SafetensorsStore::from_file(path);
    net.load_from(&mut store).map_err(|e| ModelError {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(net)
}

/// One detection in thermal pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detected {
    /// Class index into [`CLASSES`](crate::dataset::CLASSES).
    pub class: usize,
    /// Confidence.
    pub conf: f32,
    /// Box `(u0, v0, u1, v1)`.
    pub bbox: (f32, f32, f32, f32),
}

/// Decodes one frame's heatmap peaks (3 × 3 local maxima above `min_conf`) into boxes.
pub fn decode(heat: &[f32], sides: &[f32], gw: usize, gh: usize, min_conf: f32) -> Vec<Detected> {
    let k = heat.len() / (gw * gh);
    let mut out = Vec::new();
    for c in 0..k {
        let at = |x: usize, y: usize| heat[(c * gh + y) * gw + x];
        for y in 0..gh {
            for x in 0..gw {
                let p = at(x, y);
                if p < min_conf {
                    continue;
                }
                let peak = (y.saturating_sub(1)..(y + 2).min(gh))
                    .flat_map(|yy| (x.saturating_sub(1)..(x + 2).min(gw)).map(move |xx| (xx, yy)))
                    .all(|(xx, yy)| at(xx, yy) <= p);
                if !peak {
                    continue;
                }
                let s = |j: usize| sides[(j * gh + y) * gw + x] * STRIDE as f32;
                let (px, py) = (
                    (x as f32 + 0.5) * STRIDE as f32,
                    (y as f32 + 0.5) * STRIDE as f32,
                );
                out.push(Detected {
                    class: c,
                    conf: p,
                    bbox: (px - s(0), py - s(1), px + s(2), py + s(3)),
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decoding_finds_peaks_and_their_boxes() {
        let (gw, gh) = (4, 3);
        let mut heat = vec![0.0f32; 2 * gw * gh];
        heat[gw + 2] = 0.9; // class 0 at (2, 1)
        heat[gw + 1] = 0.5; // a shoulder, not a peak
        let mut sides = vec![1.0f32; 4 * gw * gh];
        sides[gw + 2] = 0.5; // left side of the peak
        let d = decode(&heat, &sides, gw, gh, 0.1);
        assert_eq!(d.len(), 1);
        let s = STRIDE as f32;
        assert_eq!(
            d[0].bbox,
            (2.5 * s - 0.5 * s, 1.5 * s - s, 2.5 * s + s, 1.5 * s + s)
        );
    }
}
