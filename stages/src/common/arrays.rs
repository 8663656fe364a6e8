//! Reading the images and `.npy` arrays of the artifacts, with their shapes checked.

use std::path::Path;

use d2rf_pipeline::StageError;
use ndarray::{Array2, Array3};

/// An RGB image as (width, height, row-major RGB in [0, 1]).
pub fn read_rgb(path: &Path) -> Result<(usize, usize, Vec<f32>), StageError> {
    let img = image::open(path).map_err(|e| StageError::input(path, format!("unreadable image: {e}")))?.to_rgb8();
    let (w, h) = img.dimensions();
    Ok((w as usize, h as usize, img.into_raw().into_iter().map(|v| v as f32 / 255.0).collect()))
}

/// A one-channel image in [0, 1].
pub fn read_gray(path: &Path) -> Result<Vec<f32>, StageError> {
    let img = image::open(path).map_err(|e| StageError::input(path, format!("unreadable mask: {e}")))?.to_luma8();
    Ok(img.into_raw().into_iter().map(|v| v as f32 / 255.0).collect())
}

/// An H×W float32 `.npy`.
pub fn read_npy2(path: &Path, w: usize, h: usize) -> Result<Vec<f32>, StageError> {
    let a: Array2<f32> = ndarray_npy::read_npy(path).map_err(|e| StageError::input(path, format!("unreadable .npy: {e}")))?;
    if a.dim() != (h, w) {
        return Err(StageError::input(path, format!("shape {:?}, expected ({h}, {w})", a.dim())));
    }
    Ok(a.iter().copied().collect())
}

/// An H×W×2 float32 `.npy` (a flow field).
pub fn read_npy3(path: &Path, w: usize, h: usize) -> Result<Vec<f32>, StageError> {
    let a: Array3<f32> = ndarray_npy::read_npy(path).map_err(|e| StageError::input(path, format!("unreadable .npy: {e}")))?;
    if a.dim() != (h, w, 2) {
        return Err(StageError::input(path, format!("shape {:?}, expected ({h}, {w}, 2)", a.dim())));
    }
    Ok(a.iter().copied().collect())
}

/// The name stem of `frames/000012.png` → `000012`: the name by which the priors of a frame are found.
pub fn stem(file: &str) -> String {
    Path::new(file).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
}
