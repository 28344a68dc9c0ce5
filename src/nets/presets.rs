//! The `config.json` of the real checkpoints gsd uses, verbatim in the fields our configs
//! read, so benchmarks (and anyone without the files) can build the real-size networks with
//! [`Weights::random`](super::Weights::random) weights.

/// facebook/dino-vits16 (ViT-S/16, 21.7 M parameters).
pub const DINO_VITS16: &str = r#"{
  "architectures": ["ViTModel"],
  "attention_probs_dropout_prob": 0.0,
  "hidden_act": "gelu",
  "hidden_dropout_prob": 0.0,
  "hidden_size": 384,
  "image_size": 224,
  "initializer_range": 0.02,
  "intermediate_size": 1536,
  "layer_norm_eps": 1e-12,
  "model_type": "vit",
  "num_attention_heads": 6,
  "num_channels": 3,
  "num_hidden_layers": 12,
  "patch_size": 16,
  "qkv_bias": true,
  "torch_dtype": "float32"
}"#;
