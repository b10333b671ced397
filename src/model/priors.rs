//! The robotic priors as loss functions (paper, "Robotic Priors and Learning Objectives").
//!
//! Shapes: `sp` is B x T x k position states of B sequences of T consecutive steps;
//! `sv = alpha (sp_t - sp_{t-1})` is B x (T-1) x k; `sa = sv_t - sv_{t-1}` is B x (T-2) x k.
//! Expectations are means over all valid samples of the mini-batch.

use candle_core::{D, Result, Tensor};
use serde::{Deserialize, Serialize};

/// The priors, in the order of the paper's Table 2.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prior {
    Variation,
    Slowness,
    Inertia,
    InertiaAbs,
    Conservation,
    Controllability,
}

impl Prior {
    pub const ALL: [Prior; 6] = [
        Prior::Variation,
        Prior::Slowness,
        Prior::Inertia,
        Prior::InertiaAbs,
        Prior::Conservation,
        Prior::Controllability,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Prior::Variation => "variation",
            Prior::Slowness => "slowness",
            Prior::Inertia => "inertia",
            Prior::InertiaAbs => "inertia_abs",
            Prior::Conservation => "conservation",
            Prior::Controllability => "controllability",
        }
    }

    /// Priors on velocities and accelerations vanish (and have no gradient) while alpha = 0.
    pub fn needs_velocity(self) -> bool {
        !matches!(self, Prior::Variation | Prior::Slowness)
    }
}

/// Euclidean norm over the last dimension.
fn norm(x: &Tensor) -> Result<Tensor> {
    x.sqr()?.sum(D::Minus1)?.sqrt()
}

/// Finite difference along time (dim 1): x_t - x_{t-1}.
fn diff(x: &Tensor) -> Result<Tensor> {
    let t = x.dim(1)?;
    x.narrow(1, 1, t - 1)? - x.narrow(1, 0, t - 1)?
}

pub fn velocity(sp: &Tensor, alpha: f64) -> Result<Tensor> {
    diff(sp)? * alpha
}

/// The same `alpha (s_p(t) - s_p(t-1))` for one frame's position state and the previous one,
/// on the f32 values that the encode tables and NFQ's states hold (the difference in f32, the
/// scaling in f64, rounded once).
pub fn velocity_of(now: &[f32], prev: &[f32], alpha: f64) -> Vec<f32> {
    now.iter().zip(prev).map(|(a, b)| (alpha * (a - b) as f64) as f32).collect()
}

pub fn acceleration(sv: &Tensor) -> Result<Tensor> {
    diff(sv)
}

/// E[exp(-||s_p(a) - s_p(b)||)] over all pairs a != b of sequences at the same time step.
pub fn variation(sp: &Tensor) -> Result<Tensor> {
    let (b, t, _) = sp.dims3()?;
    let x = sp.transpose(0, 1)?.contiguous()?; // T x B x k
    let d2 = x.unsqueeze(2)?.broadcast_sub(&x.unsqueeze(1)?)?.sqr()?.sum(D::Minus1)?; // T x B x B
    // The diagonal (a = b) is excluded; shift it away from 0 so sqrt has a finite gradient.
    let eye = Tensor::eye(b, sp.dtype(), sp.device())?;
    let off = (1.0 - &eye)?;
    let sim = (d2.broadcast_add(&eye)?.sqrt()?.neg()?.exp()?).broadcast_mul(&off)?;
    sim.sum_all()? / (t * b * (b - 1)) as f64
}

/// E[||s_p(t) - s_p(t-1)||^2], independent of alpha.
pub fn slowness(sp: &Tensor) -> Result<Tensor> {
    diff(sp)?.sqr()?.sum(D::Minus1)?.mean_all()
}

/// E[||s_a||^2].
pub fn inertia(sa: &Tensor) -> Result<Tensor> {
    sa.sqr()?.sum(D::Minus1)?.mean_all()
}

/// E[||s_a||].
pub fn inertia_abs(sa: &Tensor) -> Result<Tensor> {
    norm(sa)?.mean_all()
}

/// E[(||s_v(t)|| - ||s_v(t-1)||)^2].
pub fn conservation(sv: &Tensor) -> Result<Tensor> {
    let n = norm(sv)?.unsqueeze(2)?; // B x (T-1) x 1
    diff(&n)?.sqr()?.mean_all()
}

/// Per action dimension i: exp(-Cov(a_{t,i}, s_a(t+1)_i)), returned as a vector of length
/// action_dim. `actions` is B x T x action_dim, aligned with `sp`; `sa(t+1)` involves
/// s_p(t+1), s_p(t), s_p(t-1), so t runs over 1..T-2.
pub fn controllability(actions: &Tensor, sa: &Tensor) -> Result<Tensor> {
    let (_, t, adim) = actions.dims3()?;
    let a = actions.narrow(1, 1, t - 2)?.flatten_to(1)?; // B(T-2) x adim
    let s = sa.narrow(2, 0, adim)?.flatten_to(1)?;
    let a = a.broadcast_sub(&a.mean_keepdim(0)?)?;
    let s = s.broadcast_sub(&s.mean_keepdim(0)?)?;
    (a * s)?.mean(0)?.neg()?.exp()
}
