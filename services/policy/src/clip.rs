//! The `clip` visual encoder: CLIP ViT-B/32 (candle-transformers) over the egocentric RGB
//! frame, giving the paper's F_v — the 7×7 patch grid, each patch token through the
//! visual projection to 512-D. No package on the registries here ships CLIP's weights
//! (FACTS.md), so it loads user-supplied safetensors in Hugging Face's layout
//! (`vision_model.*`, `visual_projection.weight`); tests run it randomly initialized.

use std::path::Path;

use candle::{DType, Device, IndexOp, Module, Result, Tensor};
use candle_nn::{linear_no_bias, Linear, VarBuilder};
use candle_transformers::models::clip::vision_model::{ClipVisionConfig, ClipVisionTransformer};

/// CLIP's input normalization.
const MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
const STD: [f32; 3] = [0.268_629_54, 0.261_302_6, 0.275_777_1];

pub struct ClipEncoder {
    vision: ClipVisionTransformer,
    projection: Linear,
    config: ClipVisionConfig,
    dev: Device,
}

impl ClipEncoder {
    /// The ViT-B/32 architecture over `vb` (weights from a file, or a VarMap for tests).
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let config = ClipVisionConfig::vit_base_patch32();
        let vision = ClipVisionTransformer::new(vb.pp("vision_model"), &config)?;
        let projection = linear_no_bias(config.embed_dim, config.projection_dim, vb.pp("visual_projection"))?;
        Ok(ClipEncoder { vision, projection, config, dev: vb.device().clone() })
    }

    /// Loads Hugging Face `openai/clip-vit-base-patch32` weights from a safetensors file.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| candle::Error::Msg(format!("reading {}: {e}", path.display())))?;
        Self::new(VarBuilder::from_buffered_safetensors(bytes, DType::F32, &Device::Cpu)?)
    }

    /// Output width per patch (512).
    pub fn dim(&self) -> usize {
        self.config.projection_dim
    }

    /// F_v of an RGB frame (`width × height × 3` bytes, row-major): `(49, 512)`.
    pub fn encode(&self, rgb: &[u8], width: usize, height: usize) -> Result<Tensor> {
        if rgb.len() != width * height * 3 || width == 0 || height == 0 {
            candle::bail!("rgb has {} bytes, expected {width} × {height} × 3", rgb.len());
        }
        let size = self.config.image_size;
        // Nearest-neighbour resize to 224², then CLIP normalization, channels first.
        let mut px = vec![0f32; 3 * size * size];
        for y in 0..size {
            let sy = y * height / size;
            for x in 0..size {
                let sx = x * width / size;
                for c in 0..3 {
                    let v = rgb[(sy * width + sx) * 3 + c] as f32 / 255.0;
                    px[c * size * size + y * size + x] = (v - MEAN[c]) / STD[c];
                }
            }
        }
        let input = Tensor::from_vec(px, (1, 3, size, size), &self.dev)?;
        let states = self.vision.output_hidden_states(&input)?;
        // The last encoder layer's output (the final entry is the pooled CLS token).
        let last = &states[states.len() - 2];
        let patches = last.i((0, 1.., ..))?; // (49, 768): drop CLS
        self.projection.forward(&patches)
    }
}
