//! Networks on the [`nn`](crate::nn) runtime, one file per model (candle-transformers
//! style): a config struct with the Hugging Face field names, weights loaded by their
//! checkpoint key names, and a differentiable forward.
//!
//! - [`vit::ViTModel`]: DINO (facebook/dino-vit*), `last_hidden_state`;
//! - [`dinov2::Dinov2Model`]: DINOv2 (facebook/dinov2-*);
//! - [`dpt::DptForDepthEstimation`]: DPT depth (Intel/dpt-large, Intel/dpt-hybrid-midas with
//!   its [`bit::Bit`] backbone);
//! - [`lpips::Lpips`]: LPIPS v0.1 with an AlexNet or VGG16 trunk;
//! - [`clip_vision::ClipVisionModel`]: CLIPVisionModelWithProjection (Stable Video
//!   Diffusion's image encoder), `image_embeds`.
//!
//! ```no_run
//! # use std::sync::Arc;
//! # fn main() -> anyhow::Result<()> {
//! let ctx = gsd::nn::Ctx::new(Arc::new(gsd::gpu::Gpu::new(None)?));
//! let dino = gsd::nets::vit::ViTModel::from_pretrained(&ctx, "facebook/dino-vits16")?;
//! let x = ctx.zeros(&[1, 3, 224, 224])?;
//! let tokens = dino.forward(&ctx, &x)?; // [1, 197, 384]
//! # Ok(()) }
//! ```

pub mod bit;
pub mod clip_vision;
pub mod dinov2;
pub mod dpt;
pub mod hub;
pub mod layers;
pub mod lpips;
pub mod pos;
pub mod presets;
pub mod svd_blocks;
pub mod svd_tiles;
pub mod svd_unet;
pub mod svd_vae;
pub mod vit;
pub mod weights;

pub use bit::{Bit, BitConfig};
pub use clip_vision::{ClipVisionConfig, ClipVisionModel};
pub use dinov2::{Dinov2Config, Dinov2Model};
pub use dpt::{DPTConfig, DptForDepthEstimation, DptOutput};
pub use hub::{ModelDir, PipelineDir};
pub use lpips::{Lpips, LpipsNet};
pub use vit::{ViTConfig, ViTModel};
pub use weights::{Loader, Weights};
