//! Perception: from an observation's segmentation statistics to object detections, with
//! a configurable detector-noise model (misses, label confusions, false positives, depth
//! noise) that reproduces failure mode (b) of SAGE-Nav §V-D.

use domain::{Category, Features, Pose};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// One detected object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectDetection {
    pub category: Category,
    /// World-frame centroid, metres.
    pub centroid: [f32; 3],
    /// World floor-plane bounds `[x0, z0, x1, z1]`.
    pub extent: [f32; 4],
    /// Image-space box `[x0, y0, x1, y1]`.
    pub bbox: [u16; 4],
    pub confidence: f32,
    pub pixels: u32,
    /// The simulator instance behind the detection: an answer key for evaluation only,
    /// `None` for false positives. The graph never reads it.
    pub instance: Option<u32>,
}

/// Detector noise. `NoiseConfig::off()` and `NoiseConfig::default_level()` are the two
/// named levels every benchmark states.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NoiseConfig {
    /// Probability of missing an object seen by at least 50 pixels; smaller ones are missed
    /// more (linearly up to `miss_rate + 0.5` at one pixel). Default level 0.1.
    pub miss_rate: f32,
    /// Probability of reporting a confusable category instead (Chair↔ArmChair, Pot↔Pan …). Default 0.08.
    pub confusion_rate: f32,
    /// Expected false positives per frame. Default 0.05.
    pub false_positive_rate: f32,
    /// Depth noise, standard deviation as a fraction of distance. Default 0.03.
    pub depth_noise: f32,
    /// Smallest detectable object, pixels. Default 1 (noise off) or 4.
    pub min_pixels: u32,
}

impl NoiseConfig {
    /// Perfect perception from ground-truth segmentation.
    pub fn off() -> Self {
        NoiseConfig { miss_rate: 0.0, confusion_rate: 0.0, false_positive_rate: 0.0, depth_noise: 0.0, min_pixels: 1 }
    }

    /// The stated default noise level.
    pub fn default_level() -> Self {
        NoiseConfig { miss_rate: 0.1, confusion_rate: 0.08, false_positive_rate: 0.05, depth_noise: 0.03, min_pixels: 4 }
    }

    /// The level's name (`off` or `default`), if it is one of the two.
    pub fn name(&self) -> Option<&'static str> {
        ["off", "default"].into_iter().find(|n| Self::named(n).as_ref() == Some(self))
    }

    /// `off` or `default`, as the CLI spells them.
    pub fn named(name: &str) -> Option<Self> {
        match name {
            "off" => Some(Self::off()),
            "default" => Some(Self::default_level()),
            _ => None,
        }
    }
}

/// Categories a detector plausibly mistakes for each other.
pub fn confusable(c: Category) -> &'static [Category] {
    use Category::*;
    match c {
        Chair => &[ArmChair],
        ArmChair => &[Chair, Sofa],
        Sofa => &[ArmChair],
        Pot => &[Pan, Kettle],
        Pan => &[Pot],
        Kettle => &[Pot],
        Bowl => &[Plate, Mug],
        Plate => &[Bowl],
        Mug => &[Bowl],
        Laptop => &[Book],
        Book => &[Laptop],
        CellPhone => &[RemoteControl],
        RemoteControl => &[CellPhone],
        DeskLamp => &[FloorLamp],
        FloorLamp => &[DeskLamp],
        Toaster => &[CoffeeMachine, Microwave],
        CoffeeMachine => &[Toaster],
        Microwave => &[Oven, Toaster],
        Oven => &[Microwave],
        DiningTable => &[Desk, CoffeeTable],
        Desk => &[DiningTable],
        CoffeeTable => &[SideTable],
        SideTable => &[CoffeeTable, Dresser],
        Dresser => &[SideTable],
        GarbageCan => &[Vase],
        Vase => &[GarbageCan],
        Television => &[Painting],
        Painting => &[Television, Mirror],
        Mirror => &[Painting],
        Sink => &[Bathtub],
        Bathtub => &[Sink],
        _ => &[],
    }
}

/// Turns observation features into detections; deterministic for a given seed.
pub struct Perceiver {
    pub noise: NoiseConfig,
    rng: ChaCha8Rng,
}

impl Perceiver {
    pub fn new(noise: NoiseConfig, seed: u64) -> Self {
        Perceiver { noise, rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    fn gauss(&mut self) -> f32 {
        // Box–Muller.
        let u1: f32 = self.rng.random_range(1e-7..1.0);
        let u2: f32 = self.rng.random_range(0.0..1.0);
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f32::consts::PI * u2).cos()
    }

    /// Detections of one observation taken at `pose`.
    pub fn detect(&mut self, features: &Features, pose: &Pose) -> Vec<ObjectDetection> {
        let n = self.noise;
        let eye = [pose.x, 1.5, pose.z];
        let mut out = Vec::with_capacity(features.detections.len());
        for d in &features.detections {
            if d.pixels < n.min_pixels {
                continue;
            }
            if n.miss_rate > 0.0 {
                let small = (1.0 - d.pixels as f32 / 50.0).max(0.0) * 0.5;
                if self.rng.random_range(0.0..1.0) < n.miss_rate + small {
                    continue;
                }
            }
            let mut category = d.category;
            let mut confidence = 1.0 - (-(d.pixels as f32) / 30.0).exp();
            let alts = confusable(d.category);
            if n.confusion_rate > 0.0 && !alts.is_empty() && self.rng.random_range(0.0..1.0) < n.confusion_rate {
                category = alts[self.rng.random_range(0..alts.len())];
                confidence *= 0.6;
            }
            let mut centroid = d.centroid;
            let mut extent = d.extent;
            if n.depth_noise > 0.0 {
                // Error along the viewing ray, proportional to distance.
                let v = [centroid[0] - eye[0], centroid[1] - eye[1], centroid[2] - eye[2]];
                let s = n.depth_noise * self.gauss();
                for k in 0..3 {
                    centroid[k] += v[k] * s;
                }
                extent = [extent[0] + v[0] * s, extent[1] + v[2] * s, extent[2] + v[0] * s, extent[3] + v[2] * s];
            }
            out.push(ObjectDetection { category, centroid, extent, bbox: d.bbox, confidence, pixels: d.pixels, instance: Some(d.instance) });
        }
        if n.false_positive_rate > 0.0 && self.rng.random_range(0.0..1.0) < n.false_positive_rate && !features.cells.is_empty() {
            // A phantom of a random category at a random cell's depth.
            let cell = self.rng.random_range(0..features.cells.len());
            let depth = features.cells[cell].depth_mean.max(0.5);
            let (col, row) = ((cell % 7) as f32, (cell / 7) as f32);
            let yaw = (pose.yaw as f32).to_radians() + ((col - 3.0) / 3.0) * std::f32::consts::FRAC_PI_4;
            let (x, z) = (pose.x + yaw.sin() * depth, pose.z + yaw.cos() * depth);
            let y = (1.5 - (row - 3.0) / 3.0 * depth).clamp(0.05, 2.4);
            let c = Category::ALL[self.rng.random_range(0..Category::ALL.len())];
            if !c.is_structure() {
                out.push(ObjectDetection { category: c, centroid: [x, y, z], extent: [x - 0.1, z - 0.1, x + 0.1, z + 0.1], bbox: [0, 0, 0, 0], confidence: 0.3, pixels: 0, instance: None });
            }
        }
        out
    }
}
