//! Photographs to texture synthetic scenes with: scikit-image's bundled sample images (installed
//! with the worker environment, so they are there offline), written once as PNG under
//! `$D2RF_HOME/textures/` by the `synth_photos` worker and read from there afterwards.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use glam::Vec3;
use serde_json::json;

use super::texture::Photo;
use super::SynthError;

/// The sample images a scene may name (`skimage.data.<name>()`, all bundled with scikit-image).
pub const AVAILABLE: [&str; 12] = [
    "astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry", "retina",
    "brick", "grass", "gravel", "camera", "coins",
];

/// The photos of a `photo` scene that names none.
pub const DEFAULT: [&str; 3] = ["astronaut", "coffee", "chelsea"];

/// Longest side (px) a photo is stored at.
pub const MAX_SIDE: u32 = 512;

fn dir() -> PathBuf {
    d2rf_pipeline::PythonLayout::default_home().join("textures")
}

fn png(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}-{MAX_SIDE}.png"))
}

/// The named photos, fetched through the worker environment the first time.
pub fn load<S: AsRef<str>>(names: &[S]) -> Result<Vec<Arc<Photo>>, SynthError> {
    let dir = dir();
    let missing: Vec<&str> = names.iter().map(|n| n.as_ref()).filter(|n| !png(&dir, n).exists()).collect();
    if !missing.is_empty() {
        let env = d2rf_stages::open_python(true).map_err(|e| SynthError::Photos(e.to_string()))?;
        std::fs::create_dir_all(&dir).map_err(|source| SynthError::Io { path: dir.clone(), source })?;
        let request = json!({
            "params": {"names": missing, "max_side": MAX_SIDE},
            "inputs": {}, "files": {}, "out_dir": dir,
        });
        env.run_worker("synth_photos", &request, &d2rf_pipeline::Progress::hidden(), None)
            .map_err(|e| SynthError::Photos(e.to_string()))?;
    }
    names
        .iter()
        .map(|n| {
            let path = png(&dir, n.as_ref());
            let img = image::open(&path)
                .map_err(|source| SynthError::Image { path: path.clone(), source })?
                .to_rgb8();
            let rgb = img.pixels().map(|p| Vec3::new(p[0] as f32, p[1] as f32, p[2] as f32) / 255.0).collect();
            Ok(Arc::new(Photo { name: n.as_ref().to_string(), width: img.width() as usize, height: img.height() as usize, rgb }))
        })
        .collect()
}
