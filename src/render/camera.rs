//! Pinhole camera in OpenCV axes (x right, y down, z forward).

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// World-to-camera transform, row-major 4×4 ([R | t; 0 0 0 1]).
    pub world_to_camera: [[f32; 4]; 4],
}

impl Camera {
    /// Camera centre in world coordinates: −Rᵀt.
    pub fn center(&self) -> [f32; 3] {
        let m = &self.world_to_camera;
        let t = [m[0][3], m[1][3], m[2][3]];
        let mut c = [0.0f32; 3];
        for (j, cj) in c.iter_mut().enumerate() {
            *cj = -(m[0][j] * t[0] + m[1][j] * t[1] + m[2][j] * t[2]);
        }
        c
    }

    /// Reads the `gsd render --camera` JSON format.
    pub fn from_json_file(path: &std::path::Path) -> Result<Camera> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading camera file {}", path.display()))?;
        let cam: Camera = serde_json::from_str(&text).with_context(|| {
            format!(
                "{}: not a camera JSON {{width,height,fx,fy,cx,cy,world_to_camera}}",
                path.display()
            )
        })?;
        cam.validate()
            .with_context(|| format!("camera file {}", path.display()))?;
        Ok(cam)
    }

    pub fn validate(&self) -> Result<()> {
        anyhow::ensure!(
            self.width > 0 && self.height > 0,
            "image size {}x{} is empty",
            self.width,
            self.height
        );
        anyhow::ensure!(
            self.fx.is_finite() && self.fy.is_finite() && self.fx > 0.0 && self.fy > 0.0,
            "focal lengths must be positive and finite (fx={}, fy={})",
            self.fx,
            self.fy
        );
        anyhow::ensure!(
            self.cx.is_finite() && self.cy.is_finite(),
            "principal point is not finite"
        );
        anyhow::ensure!(
            self.world_to_camera.iter().flatten().all(|v| v.is_finite()),
            "world_to_camera has non-finite entries"
        );
        Ok(())
    }
}

/// Settings of one render (gsplat defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderSettings {
    /// Active SH degree (≤ the model's stored degree).
    pub sh_degree: u32,
    pub background: [f32; 3],
    pub near: f32,
    pub far: f32,
    /// Added to the 2D covariance diagonal (px²).
    pub eps2d: f32,
    /// Detach the view direction in SH evaluation from the means (gsplat parity tests).
    pub detach_view_dir: bool,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            sh_degree: 3,
            background: [0.0; 3],
            near: 0.01,
            far: 1e10,
            eps2d: 0.3,
            detach_view_dir: false,
        }
    }
}
