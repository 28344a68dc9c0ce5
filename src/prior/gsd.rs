//! One Guidance Score Distillation update on a clean video latent z₀ (RealisticDreamer §3.2–3.3),
//! network-agnostic: DDIM-invert z₀ to t − τ and t ([`super::ddim`]), predict the noise at both,
//! correct each prediction with the guidance gradient (Eq. 8–9, [`super::guidance`]), and return
//! the gradient on z₀ of Eq. 7, λ_GSD·ω(t)·(F_t − F_{t−τ}); without guidance it is the plain
//! video SDS-DDIM gradient of Eq. 6, ω(t)·(ε̂_t − ε̂_{t−τ}).
//!
//! The caller owns the networks: `predict(x, level)` is the UNet's ε̂ (through SVD's VP view,
//! conditioned on the first training image), `energy(x̂₀)` is Σ η_i·D_i measured on the decoded
//! clean estimate (DINO and depth terms). The caller then back-propagates the returned
//! gradient through the VAE encoder into the rendered frames.

use super::ddim::{invert, Levels};
use super::guidance::{guidance_gradient, guidance_weight, guided_eps, GuidancePath};
use crate::nn::{Ctx, Tensor};
use crate::rng::Rng;
use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

/// ω(t), the weight of the update at level t.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Omega {
    /// 1.
    One,
    /// 1 − ᾱ_t (DreamFusion's choice for SDS).
    OneMinusAlphaBar,
    /// √((1 − ᾱ_t)/ᾱ_t) = σ_t (ISM / LucidDreamer's choice for the DDIM-inverted update).
    Sigma,
}

impl Omega {
    pub fn at(self, alpha_bar_t: f64) -> f64 {
        match self {
            Omega::One => 1.0,
            Omega::OneMinusAlphaBar => 1.0 - alpha_bar_t,
            Omega::Sigma => ((1.0 - alpha_bar_t) / alpha_bar_t).sqrt(),
        }
    }
}

/// A guidance energy: Σ η_i·D_i of the clean estimate x̂₀, a scalar tensor.
pub type Energy<'a> = dyn FnMut(&Tensor) -> Result<Tensor> + 'a;

/// Where the guidance of Eq. 8 acts and with which sign.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GuidanceForm {
    /// F_t = ε̂_t + λ_t·∇_{x_t}D and F_{t−τ} = ε̂_{t−τ}: the correction makes the clean
    /// estimate x̂₀(x_t, F_t) lower the energy (classifier guidance's sign, as in Universal
    /// Guidance), and it acts on the prediction the render is pulled toward, not on the
    /// inversion's own noise, so the update −ω(F_t − F_{t−τ}) lowers the energy of the render
    /// too. Tested by effect (tests/prior_gsd_effect.rs).
    Target,
    /// Eq. 7–8 as printed: F = ε̂ − λ·∇_x D at both levels. Each correction alone raises the
    /// energy of its x̂₀; the update lowers it only because the correction at t − τ (larger:
    /// λ·∇_x = ρ·∇_{x̂₀}/√(1 − ᾱ)) outweighs the one at t, and at t − τ = 0 that is
    /// γ(0) ≈ 34 times ρ. Kept for comparison with the paper.
    Literal,
}

/// What the semantic guidance (Eq. 10–11) compares between frame s and y^k.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Semantic {
    /// DINO `last_hidden_state` (class token and patch tokens): the paper's term.
    Dino,
    /// The pixels themselves (the paper's "pixel-level guidance" ablation, Table 5).
    Pixel,
    /// No semantic term ("w/o second-camera guidance", Table 4).
    Off,
}

/// The settings of one update (the `gsd.update` config section): λ_GSD, ω(t), τ, K, the
/// t range and the guidance terms. Defaults and the reading of the paper behind each are
/// documented per field; the paper leaves most numbers open.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GsdSettings {
    /// λ_GSD of Eq. 15 (the paper gives no value): 1e-3, from the oracle sweep
    /// (docs/gsd_oracle.md: the largest test-view gain with a perfect and an imperfect prior,
    /// the train views unharmed; 1e-2 and 1e-1 gain less and cost them). The log's ratio of
    /// the GSD and the other gradients on the means is the check for another prior's latent
    /// scale.
    pub weight: f64,
    /// ω(t) of Eq. 6–7: 1 − ᾱ_t, DreamFusion's SDS weighting (the paper does not say).
    pub omega: Omega,
    /// τ, the gap between the two compared levels: 50 (LucidDreamer's δ_T for ISM, which
    /// Eq. 6 follows).
    pub tau: usize,
    /// K, the DDIM inversion steps from 0 to t − τ: 3.
    pub inversion_steps: usize,
    /// Levels t are drawn uniformly from [t_min, t_max] on the 1000-step grid: 50 … 500
    /// (a prior refining a reconstruction, not generating from noise, so the upper half of
    /// the grid is left out; t_min ≥ τ keeps t − τ on the grid).
    pub t_min: usize,
    pub t_max: usize,
    /// ρ_t of λ_t = γ(t)·ρ_t (Eq. 9), constant: 1000, from the oracle sweep with pixel-level
    /// guidance (docs/gsd_oracle.md): the guidance part of the update is ~1e-3·ρ of the
    /// unguided part there, so ρ ≤ 10 changes nothing; 1000 adds 0.14 dB with a perfect prior
    /// and costs the train views nothing with an imperfect one.
    pub rho: f64,
    /// How the guidance gradient reaches x_t: through the decoder only (the paper's Eq. 8
    /// with x̂₀ of Eq. 5 at fixed ε̂), or also through the UNet (FreeDoM style).
    pub guidance_path: GuidancePath,
    /// Where Eq. 8's correction acts and with which sign: `target` (the prediction at t, in
    /// the direction that lowers the energy) or `literal` (both levels, as printed); see
    /// [`GuidanceForm`].
    pub guidance_form: GuidanceForm,
    /// Reverses the update (−λ_GSD): a control for tests of effect, which must then see the
    /// scene get worse; never useful for training.
    pub reverse: bool,
    /// The semantic term (Eq. 10–11): DINO features by default.
    pub semantic: Semantic,
    /// η of the semantic term: 1.
    pub eta_semantic: f64,
    /// The warped-depth term (Eq. 12–14): on.
    pub depth_guidance: bool,
    /// η of the depth term: 1.
    pub eta_depth: f64,
}

impl Default for GsdSettings {
    fn default() -> Self {
        GsdSettings {
            weight: 1e-3,
            omega: Omega::OneMinusAlphaBar,
            tau: 50,
            inversion_steps: 3,
            t_min: 50,
            t_max: 500,
            rho: 1000.0,
            guidance_path: GuidancePath::Decoder,
            guidance_form: GuidanceForm::Target,
            reverse: false,
            semantic: Semantic::Dino,
            eta_semantic: 1.0,
            depth_guidance: true,
            eta_depth: 1.0,
        }
    }
}

impl GsdSettings {
    pub fn validate(&self) -> Result<()> {
        let finite = |name: &str, v: f64| -> Result<()> {
            ensure!(v.is_finite(), "gsd.{name} = {v} must be finite");
            Ok(())
        };
        finite("weight", self.weight)?;
        finite("rho", self.rho)?;
        finite("eta_semantic", self.eta_semantic)?;
        finite("eta_depth", self.eta_depth)?;
        ensure!(self.tau >= 1, "gsd.tau must be at least 1");
        ensure!(
            self.inversion_steps >= 1,
            "gsd.inversion_steps must be at least 1"
        );
        ensure!(
            self.t_min <= self.t_max,
            "gsd.t_min {} is above gsd.t_max {}",
            self.t_min,
            self.t_max
        );
        ensure!(
            self.tau <= self.t_min,
            "gsd.tau {} must not exceed gsd.t_min {} (t − τ ≥ 0)",
            self.tau,
            self.t_min
        );
        Ok(())
    }

    /// Whether any guidance term is on (otherwise the step is Eq. 6).
    pub fn guided(&self) -> bool {
        self.semantic != Semantic::Off || self.depth_guidance
    }

    /// A level t uniform in [t_min, t_max].
    pub fn sample_t(&self, rng: &mut Rng) -> usize {
        sample_level(rng, self.t_min, self.t_max)
    }

    /// λ_GSD with the sign of `reverse`.
    pub fn signed_weight(&self) -> f64 {
        if self.reverse {
            -self.weight
        } else {
            self.weight
        }
    }
}

/// The gradient on z₀ and what the log reports about it.
pub struct Update {
    /// ∂L_GSD/∂z₀ = λ_GSD·ω(t)·(F_t − F_{t−τ}).
    pub grad_z0: Tensor,
    pub t: usize,
    pub t_prev: usize,
    /// ‖F_t − F_{t−τ}‖₂.
    pub diff_norm: f32,
    /// ‖ω(ε̂_t − ε̂_{t−τ})‖₂, the unguided part (Eq. 6).
    pub sds_norm: f32,
    /// ‖ω(F_t − F_{t−τ}) − ω(ε̂_t − ε̂_{t−τ})‖₂, the guidance part (0 without guidance).
    pub guidance_norm: f32,
    /// Guidance energy at x_t (0 without guidance) and at x_{t−τ} (where it was measured).
    pub energy_t: f32,
    pub energy_prev: Option<f32>,
}

/// A level t uniform in [t_min, t_max] (integers, inclusive), drawn from `rng`.
pub fn sample_level(rng: &mut Rng, t_min: usize, t_max: usize) -> usize {
    t_min + rng.below(t_max - t_min + 1)
}

/// Eq. 8–9 at one level: the corrected prediction F (in the form `s.guidance_form`), ε̂(x) and the
/// energy of x̂₀(x, ε̂). `eps_of` computes ε̂ from x ([`GuidancePath`] says whether it is
/// differentiated).
pub fn guided_prediction(
    ctx: &Ctx,
    s: &GsdSettings,
    x: &Tensor,
    alpha_bar: f64,
    eps_of: &mut dyn FnMut(&Tensor) -> Result<Tensor>,
    energy: &mut Energy,
) -> Result<(Tensor, Tensor, f32)> {
    let (g, e, eps) = guidance_gradient(ctx, x, alpha_bar, s.guidance_path, eps_of, energy)?;
    let _off = ctx.no_grad();
    // guided_eps is Eq. 8 as printed, ε̂ − λ·∇: the target form passes −λ
    let sign = match s.guidance_form {
        GuidanceForm::Target => -1.0,
        GuidanceForm::Literal => 1.0,
    };
    let lambda = sign * guidance_weight(alpha_bar, s.rho);
    Ok((guided_eps(ctx, &eps, &g, lambda)?, eps, e))
}

/// ‖x‖₂ read back.
fn norm(ctx: &Ctx, x: &Tensor) -> Result<f32> {
    ctx.scalar(&ctx.sqrt(&ctx.sum_all(&ctx.square(x)?)?)?)
}

/// One GSD update at level `t` (module docs). `energy` None is Eq. 6 (no guidance: the
/// prediction at t − τ is the one the inversion already made, so the predictor runs K + 1
/// times); with an energy, level t costs one guidance backward (and, in the literal form,
/// level t − τ another).
#[allow(clippy::too_many_arguments)]
pub fn gsd_update(
    ctx: &Ctx,
    s: &GsdSettings,
    z0: &Tensor,
    alphas_cumprod: &[f32],
    t: usize,
    start_noise: Option<&Tensor>,
    predict: &mut dyn FnMut(&Tensor, usize) -> Result<Tensor>,
    mut energy: Option<&mut Energy>,
) -> Result<Update> {
    ensure!(
        s.tau >= 1 && s.tau <= t,
        "GSD: τ = {} must be in [1, t = {t}]",
        s.tau
    );
    let t_prev = t - s.tau;
    let z0 = z0.detach();
    let levels = Levels {
        t_prev,
        t,
        steps: s.inversion_steps,
    };
    let inv = ctx.phase("inversion", || {
        invert(ctx, &z0, alphas_cumprod, levels, start_noise, predict)
    })?;
    let ab = |i: usize| alphas_cumprod[i] as f64;
    let omega = s.omega.at(ab(t));
    // (ε̂_t, F_t, F_{t−τ}, energy at t, energy at t − τ)
    let (eps_t, f_t, f_prev, energy_t, energy_prev) = match energy.as_mut() {
        None => {
            let _off = ctx.no_grad();
            let eps_t = predict(&inv.x_t, t)?;
            (eps_t.clone(), eps_t, inv.eps_prev.clone(), 0.0, None)
        }
        Some(energy) => {
            let mut guided = |x: &Tensor,
                              level: usize,
                              eps_of: &mut dyn FnMut(&Tensor) -> Result<Tensor>|
             -> Result<(Tensor, Tensor, f32)> {
                guided_prediction(ctx, s, x, ab(level), eps_of, &mut **energy)
            };
            let (f_t, eps_t, e_t) = guided(&inv.x_t, t, &mut |x| predict(x, t))?;
            let (f_prev, e_prev) = match (s.guidance_form, s.guidance_path) {
                (GuidanceForm::Target, _) => (inv.eps_prev.clone(), None),
                // On the decoder path ε̂ is a constant, and the inversion's last step already
                // predicted it at x_{t−τ}: one call saved. The UNet path differentiates it.
                (GuidanceForm::Literal, GuidancePath::Decoder) => {
                    let (f, _, e) = guided(&inv.x_prev, t_prev, &mut |_| Ok(inv.eps_prev.clone()))?;
                    (f, Some(e))
                }
                (GuidanceForm::Literal, GuidancePath::Unet) => {
                    let (f, _, e) = guided(&inv.x_prev, t_prev, &mut |x| predict(x, t_prev))?;
                    (f, Some(e))
                }
            };
            (eps_t, f_t, f_prev, e_t, e_prev)
        }
    };
    let _off = ctx.no_grad();
    let diff = ctx.sub(&f_t, &f_prev)?;
    let sds = ctx.scale(&ctx.sub(&eps_t, &inv.eps_prev)?, omega as f32)?;
    let guidance = ctx.sub(&ctx.scale(&diff, omega as f32)?, &sds)?;
    let grad_z0 = ctx.scale(&diff, (s.signed_weight() * omega) as f32)?;
    Ok(Update {
        grad_z0,
        t,
        t_prev,
        diff_norm: norm(ctx, &diff)?,
        sds_norm: norm(ctx, &sds)?,
        guidance_norm: norm(ctx, &guidance)?,
        energy_t,
        energy_prev,
    })
}
