//! Input formats: COLMAP models (binary and text), nerfstudio / instant-ngp / Blender
//! `transforms.json`, Inria 3DGS `.ply`, and archives (`.zip`, `.tar`) holding them.
//!
//! Everything a user can get wrong is reported as a [`SceneError`] naming the file and the
//! place (line, byte offset, field or frame index) and what was wrong. Loaders never panic on
//! malformed input. All poses are converted once, at load, to the OpenCV convention used by the
//! rest of the crate: world-to-camera, camera looks down +z, +y points down in the image.

mod types;
pub use types::*;
