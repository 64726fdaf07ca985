//! 3D Gaussian Splatting on wgpu: device set-up, cameras, SH, forward, backward, Adam,
//! densification and training. (Filled in by the 3DGS engine issue.)

pub mod cli;
