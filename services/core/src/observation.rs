//! What the agent perceives: a full egocentric frame (depth, instance and category
//! segmentation, RGB) and the compact features derived from it once per state.

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::{Category, Pose};

/// Side of the coarse semantic grid (the analogue of CLIP ViT-B/32's 7×7 patches).
pub const FEATURE_GRID: usize = 7;

/// A full rendered frame, row-major from the top-left pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// Planar depth along the camera axis, metres; `f32::INFINITY` where nothing was hit.
    pub depth: Vec<f32>,
    /// Instance id per pixel; 0 where nothing was hit.
    pub instance: Vec<u32>,
    /// Category code per pixel ([`Category::code`]); `u16::MAX` where nothing was hit.
    pub category: Vec<u16>,
    /// Shaded colour, 3 bytes per pixel.
    pub rgb: Vec<u8>,
}

/// One instance seen in a frame, with its ground-truth segmentation statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    pub instance: u32,
    pub category: Category,
    /// Pixels of the frame covered by the instance.
    pub pixels: u32,
    /// Image-space box `[x0, y0, x1, y1]`, inclusive, in pixels.
    pub bbox: [u16; 4],
    /// Mean of the back-projected pixels, world frame, metres.
    pub centroid: [f32; 3],
    /// Mean planar depth of its pixels, metres.
    pub depth_mean: f32,
    /// World-frame floor-plane bounds of the back-projected pixels `[x0, z0, x1, z1]`.
    pub extent: [f32; 4],
}

/// One cell of the coarse semantic grid.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CellStats {
    /// The cell's categories with the fraction of its pixels each covers, largest first.
    pub coverage: Vec<(Category, f32)>,
    /// Mean planar depth of the cell's hit pixels, metres (0 if none).
    pub depth_mean: f32,
    /// Smallest planar depth in the cell, metres (0 if none).
    pub depth_min: f32,
}

/// Everything consumers need from an observation, computed once per state and cacheable.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Features {
    /// Resolution the features were computed at.
    pub resolution: u32,
    /// Instances visible by the success test (frustum, 1.5 m, unoccluded), ascending.
    pub visible: Vec<u32>,
    /// Every object instance with at least one pixel, ascending by instance id.
    pub detections: Vec<Detection>,
    /// `FEATURE_GRID × FEATURE_GRID` cells, row-major.
    pub cells: Vec<CellStats>,
    /// A planar scan from depth: per image column, the farthest floor point seen (free
    /// space runs from the agent to it) and the nearest wall point, world `(x, z)`.
    pub scan: FloorScan,
}

/// Free space and walls seen in one frame, one entry per image column that shows them.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FloorScan {
    pub floor: Vec<[f32; 2]>,
    pub walls: Vec<[f32; 2]>,
}

impl FloorScan {
    /// Calls `f` with points every at most `step` metres along each ray from the agent
    /// at `(x, z)` to a floor point, both ends included: the free space the scan saw.
    pub fn for_each_free(&self, x: f32, z: f32, step: f32, mut f: impl FnMut(f32, f32)) {
        for p in &self.floor {
            let (dx, dz) = (p[0] - x, p[1] - z);
            let n = ((dx * dx + dz * dz).sqrt() / step).ceil() as usize;
            for k in 0..=n {
                let t = if n == 0 { 0.0 } else { k as f32 / n as f32 };
                f(x + dx * t, z + dz * t);
            }
        }
    }
}

/// What to render on an `observe` call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObserveOptions {
    /// Square resolution in pixels (1..=1024).
    pub resolution: u32,
    /// Return the full frame as well as the features (never cached).
    pub frame: bool,
}

impl Default for ObserveOptions {
    fn default() -> Self {
        Self { resolution: 64, frame: false }
    }
}

/// An observation at a pose.
#[derive(Debug, Clone)]
pub struct Observation {
    pub pose: Pose,
    pub features: Arc<Features>,
    pub frame: Option<Frame>,
}
