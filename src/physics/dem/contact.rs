//! Contact laws: a normal sub-model, a tangential spring with history and Coulomb limit, and an
//! optional rolling resistance, composed as in LIGGGHTS (`pair gran model … tangential …
//! rolling_friction …`).
//!
//! [`ContactProps`] is what a user sets for a pair of materials; [`PairParams`] is the
//! precomputed, kernel-ready form. Every law here uses one convention, shared by
//! particle–particle and particle–wall contacts:
//!
//! * `n` is the unit normal from particle *i* towards its partner *j* (or towards the wall);
//! * `delta` > 0 is the overlap `r_i + r_j − |x_j − x_i|` (m);
//! * `v_rel` is the velocity of *j*'s surface relative to *i*'s at the contact point (m/s);
//! * the returned force acts on *i*; *j* gets its negative.
//!
//! The kernels are monomorphised over the law (`HERTZ`), the damping form (`RATIO`) and rolling
//! resistance (`ROLL`), so the benchmark's linear law with constant damping pays for nothing it
//! does not use.

use crate::physics::math::{V3, ZERO, axpy, cross, dot, norm2, scale};

/// The normal (and matching tangential) stiffness law.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum NormalLaw {
    /// Linear spring (Cundall & Strack 1979, the reference paper's model): `F_n = k_n δ`, and a
    /// tangential spring `F_t = k_t ξ`. `kn` and `kt` in N/m (paper: 1e5 N/m each).
    Linear {
        /// Normal stiffness k_n (N/m).
        kn: f64,
        /// Tangential (shear) stiffness k_t (N/m).
        kt: f64,
    },
    /// Hertz (1882) normal force `F_n = (4/3) E* √R* δ^{3/2}` with the Mindlin (1949) no-slip
    /// tangential stiffness `k_t = 8 G* √(R* δ)`, as in LIGGGHTS' `hertz` model. `R*` is the
    /// effective radius `r_i r_j / (r_i + r_j)` (a wall counts as infinite radius).
    HertzMindlin {
        /// Effective Young's modulus E* (Pa); for two equal materials `E / (2 (1 − ν²))`.
        young_eff: f64,
        /// Effective shear modulus G* (Pa); for two equal materials `E / (4 (2 − ν)(1 + ν))`.
        shear_eff: f64,
    },
}

impl NormalLaw {
    /// Hertz–Mindlin between two materials of Young's moduli `e1`, `e2` (Pa) and Poisson ratios
    /// `nu1`, `nu2`: `1/E* = (1−ν₁²)/E₁ + (1−ν₂²)/E₂`, `1/G* = 2(2−ν₁)(1+ν₁)/E₁ + 2(2−ν₂)(1+ν₂)/E₂`.
    pub fn hertz_mindlin(e1: f64, nu1: f64, e2: f64, nu2: f64) -> Self {
        let young_eff = 1.0 / ((1.0 - nu1 * nu1) / e1 + (1.0 - nu2 * nu2) / e2);
        let shear_eff =
            1.0 / (2.0 * (2.0 - nu1) * (1.0 + nu1) / e1 + 2.0 * (2.0 - nu2) * (1.0 + nu2) / e2);
        NormalLaw::HertzMindlin {
            young_eff,
            shear_eff,
        }
    }

    fn is_hertz(&self) -> bool {
        matches!(self, NormalLaw::HertzMindlin { .. })
    }
}

/// How contacts dissipate energy.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Damping {
    /// Coefficient of restitution e in [0.05, 1] of a binary head-on collision.
    ///
    /// Linear law: the damping ratio ζ (normal and tangential) is the one for which a collision
    /// with the no-tension cut-off used here (the force is never attractive, so the contact ends
    /// when `k δ + c δ̇` reaches zero, before the overlap does) rebounds with exactly `e`
    /// (Schwager & Pöschel 2007, Phys. Rev. E 75, 051304); see [`restitution_linear`]. Plain
    /// `ζ = −ln e / √(π² + ln² e)` would give a larger rebound than asked for.
    ///
    /// Hertz law: Tsuji et al. (1992) as in LIGGGHTS, `c = 2 √(5/6) |β| √(m* S)`, with
    /// `β = ln e / √(ln² e + π²)` and `S` the current normal (or tangential) stiffness
    /// `dF/dδ`. Its rebound is close to, not exactly, `e`.
    Restitution(f64),
    /// Fraction of critical damping, `c = 2 ζ √(m* k)` (k the current stiffness), normal and
    /// tangential.
    Ratio {
        /// Normal damping ratio ζ_n (dimensionless, 0 ≤ ζ < 1).
        normal: f64,
        /// Tangential damping ratio ζ_t (dimensionless).
        tangential: f64,
    },
    /// Constant dashpot coefficients (N·s/m), as LIGGGHTS' `absolute_damping on`.
    Absolute {
        /// Normal dashpot c_n (N·s/m).
        normal: f64,
        /// Tangential dashpot c_t (N·s/m).
        tangential: f64,
    },
}

/// Contact properties of one pair of materials.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ContactProps {
    /// Stiffness law.
    pub law: NormalLaw,
    /// Dissipation.
    pub damping: Damping,
    /// Coulomb friction coefficient μ (dimensionless; paper: 0.5).
    pub friction: f64,
    /// Rolling-resistance coefficient μ_r (dimensionless, 0 = off): a constant directional
    /// torque `M_r = −μ_r R* F_n ω̂_r` opposing the relative rolling velocity `ω_r` (the tangential
    /// part of `ω_i − ω_j`), LIGGGHTS' `rolling_friction cdt` (Zhou et al. 1999).
    pub rolling_friction: f64,
}

impl ContactProps {
    /// The reference paper's contact: linear, `kn = kt = 1e5 N/m`, friction 0.5, with the given
    /// damping.
    pub fn linear(kn: f64, kt: f64, friction: f64, damping: Damping) -> Self {
        ContactProps {
            law: NormalLaw::Linear { kn, kt },
            damping,
            friction,
            rolling_friction: 0.0,
        }
    }

    /// Checks every number; `what` names the pair in the message.
    pub fn validate(&self, what: &str) -> Result<(), String> {
        let pos = |v: f64, name: &str| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!(
                    "{what}: {name} must be positive and finite, got {v}"
                ))
            }
        };
        let nonneg = |v: f64, name: &str| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(format!(
                    "{what}: {name} must be non-negative and finite, got {v}"
                ))
            }
        };
        match self.law {
            NormalLaw::Linear { kn, kt } => {
                pos(kn, "normal stiffness kn")?;
                nonneg(kt, "tangential stiffness kt")?;
            }
            NormalLaw::HertzMindlin {
                young_eff,
                shear_eff,
            } => {
                pos(young_eff, "effective Young's modulus")?;
                pos(shear_eff, "effective shear modulus")?;
            }
        }
        match self.damping {
            Damping::Restitution(e) => {
                if !(0.05..=1.0).contains(&e) {
                    return Err(format!(
                        "{what}: restitution coefficient must be in [0.05, 1], got {e}"
                    ));
                }
            }
            Damping::Ratio { normal, tangential } => {
                for (v, name) in [
                    (normal, "normal damping ratio"),
                    (tangential, "tangential damping ratio"),
                ] {
                    if !(0.0..1.0).contains(&v) {
                        return Err(format!("{what}: {name} must be in [0, 1), got {v}"));
                    }
                }
            }
            Damping::Absolute { normal, tangential } => {
                nonneg(normal, "normal dashpot coefficient")?;
                nonneg(tangential, "tangential dashpot coefficient")?;
            }
        }
        nonneg(self.friction, "friction coefficient")?;
        nonneg(self.rolling_friction, "rolling-friction coefficient")?;
        Ok(())
    }
}

/// Restitution of a binary collision of the linear spring-dashpot with damping ratio `zeta`
/// (0 ≤ ζ < 1) and the no-tension cut-off (Schwager & Pöschel 2007): the contact ends at phase
/// `φ_e = π − atan2(2ζ√(1−ζ²), 1−2ζ²)` of the damped oscillation, when the force reaches zero,
/// and `e = −exp(−ζ φ_e / √(1−ζ²)) · (cos φ_e − ζ/√(1−ζ²) · sin φ_e)`.
pub fn restitution_linear(zeta: f64) -> f64 {
    let s = (1.0 - zeta * zeta).sqrt();
    let phi = std::f64::consts::PI - (2.0 * zeta * s).atan2(1.0 - 2.0 * zeta * zeta);
    -(-zeta * phi / s).exp() * (phi.cos() - zeta / s * phi.sin())
}

/// Inverse of [`restitution_linear`] by bisection (to 1e-14 in ζ); `e` in [0.05, 1].
pub fn damping_ratio_for_restitution(e: f64) -> f64 {
    if e >= 1.0 {
        return 0.0;
    }
    let (mut lo, mut hi) = (0.0_f64, 0.99_f64);
    while hi - lo > 1e-14 {
        let mid = 0.5 * (lo + hi);
        // restitution falls as damping rises
        if restitution_linear(mid) > e {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Kernel-ready parameters of one material pair.
///
/// Stiffness and damping are stored in the one form `c = c_abs + c_ratio √(m* k)`, where `k` is the
/// current stiffness (`kn` for the linear law, `2 E* √(R* δ)` for Hertz), so that every damping
/// option costs the same multiply-adds in the kernel.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PairParams {
    /// Linear: k_n (N/m). Hertz: 2 E* (Pa), the normal stiffness is `kn √(R* δ)`.
    pub kn: f64,
    /// Linear: k_t (N/m). Hertz: 8 G* (Pa), the tangential stiffness is `kt √(R* δ)`.
    pub kt: f64,
    /// Constant normal dashpot (N·s/m).
    pub cn_abs: f64,
    /// Constant tangential dashpot (N·s/m).
    pub ct_abs: f64,
    /// Normal dashpot per √(m* k_n) (dimensionless).
    pub cn_ratio: f64,
    /// Tangential dashpot per √(m* k_t) (dimensionless).
    pub ct_ratio: f64,
    /// Coulomb friction μ.
    pub mu: f64,
    /// Rolling-resistance coefficient μ_r.
    pub mu_roll: f64,
    /// `1 / kt` (0 when `kt` is 0), for the sliding update of the spring.
    pub inv_kt: f64,
}

impl PairParams {
    /// Precomputes the kernel form of `p`.
    pub fn from_props(p: &ContactProps) -> Self {
        let (kn, kt) = match p.law {
            NormalLaw::Linear { kn, kt } => (kn, kt),
            NormalLaw::HertzMindlin {
                young_eff,
                shear_eff,
            } => (2.0 * young_eff, 8.0 * shear_eff),
        };
        let (cn_abs, ct_abs, cn_ratio, ct_ratio) = match p.damping {
            Damping::Absolute { normal, tangential } => (normal, tangential, 0.0, 0.0),
            Damping::Ratio { normal, tangential } => (0.0, 0.0, 2.0 * normal, 2.0 * tangential),
            Damping::Restitution(e) => {
                if p.law.is_hertz() {
                    let ln = e.ln();
                    let beta = ln / (ln * ln + std::f64::consts::PI.powi(2)).sqrt();
                    let c = 2.0 * (5.0_f64 / 6.0).sqrt() * beta.abs();
                    (0.0, 0.0, c, c)
                } else {
                    let z = damping_ratio_for_restitution(e);
                    (0.0, 0.0, 2.0 * z, 2.0 * z)
                }
            }
        };
        PairParams {
            kn,
            kt,
            cn_abs,
            ct_abs,
            cn_ratio,
            ct_ratio,
            mu: p.friction,
            mu_roll: p.rolling_friction,
            inv_kt: if kt > 0.0 { 1.0 / kt } else { 0.0 },
        }
    }

    /// Whether the ratio part of the damping is used (the kernel then needs m*).
    pub fn uses_ratio(&self) -> bool {
        self.cn_ratio != 0.0 || self.ct_ratio != 0.0
    }
}

/// What one contact does to particle *i*.
#[derive(Clone, Copy, Debug, Default, serde::Serialize, serde::Deserialize)]
pub(crate) struct ContactOut {
    /// Total force on *i* (N).
    pub force: V3,
    /// `n × F_t` (N): the torque on *i* is `r_i (n × F_t)`, and on *j* `r_j (n × F_t)`.
    pub n_cross_ft: V3,
    /// Rolling-resistance torque on *i* (N·m); *j* gets its negative.
    pub roll_torque: V3,
    /// New tangential spring elongation ξ (m).
    pub hist: V3,
}

/// One contact's force: the normal law, the tangential spring with history and Coulomb limit,
/// and the optional rolling torque. Straight-line code (the Coulomb limit and the rolling
/// direction are selects), so that the pair kernel can vectorise it across contacts.
///
/// `r_eff` is R* (m), `m_eff` is m* (kg, used only when `RATIO`), `w_rel` is `ω_i − ω_j` (rad/s,
/// used only when `ROLL`), `hist` the tangential spring elongation ξ (m); the returned
/// [`ContactOut::hist`] is its new value.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn contact_force<const HERTZ: bool, const RATIO: bool, const ROLL: bool>(
    p: &PairParams,
    dt: f64,
    n: V3,
    delta: f64,
    v_rel: V3,
    r_eff: f64,
    m_eff: f64,
    w_rel: V3,
    hist: V3,
) -> ContactOut {
    let vn = dot(v_rel, n);
    let vt = axpy(v_rel, n, -vn);

    // Stiffnesses: constant for the linear law, ∝ √(R* δ) for Hertz–Mindlin.
    let (kn, kt, f_el) = if HERTZ {
        let a = (r_eff * delta).sqrt();
        let kn = p.kn * a;
        (kn, p.kt * a, (2.0 / 3.0) * kn * delta)
    } else {
        (p.kn, p.kt, p.kn * delta)
    };
    let (cn, ct) = if RATIO {
        (
            p.cn_abs + p.cn_ratio * (m_eff * kn).sqrt(),
            p.ct_abs + p.ct_ratio * (m_eff * kt).sqrt(),
        )
    } else {
        (p.cn_abs, p.ct_abs)
    };
    // vn < 0 while approaching: the dashpot adds to the repulsion. No tension (limitForce).
    let fn_mag = (f_el - cn * vn).max(0.0);

    // Tangential spring: keep it in the current tangent plane, then stretch by the slip.
    let h = axpy(hist, n, -dot(hist, n));
    let h = axpy(h, vt, dt);
    let ft_trial = axpy(scale(h, kt), vt, ct);
    let ft2 = norm2(ft_trial);
    let limit = p.mu * fn_mag;
    // Selects, not branches: the pair kernel evaluates blocks of contacts lane by lane and
    // relies on this being straight-line code to vectorise it.
    let sliding = ft2 > limit * limit;
    let s = if sliding {
        limit / ft2.sqrt().max(1e-300)
    } else {
        1.0
    };
    let ft = scale(ft_trial, s);
    // While sliding the spring holds exactly the Coulomb force, minus its dashpot part.
    let inv_kt = if HERTZ {
        if kt > 0.0 { 1.0 / kt.max(1e-300) } else { 0.0 }
    } else {
        p.inv_kt
    };
    let h_slide = scale(axpy(ft, vt, -ct), inv_kt);
    let hist = [
        if sliding { h_slide[0] } else { h[0] },
        if sliding { h_slide[1] } else { h[1] },
        if sliding { h_slide[2] } else { h[2] },
    ];

    let force = axpy(ft, n, -fn_mag);
    let n_cross_ft = cross(n, ft);

    let roll_torque = if ROLL {
        let wt = axpy(w_rel, n, -dot(w_rel, n));
        let w2 = norm2(wt);
        let m = p.mu_roll * r_eff * fn_mag;
        let f = if w2 > 0.0 {
            -m / w2.sqrt().max(1e-300)
        } else {
            0.0
        };
        scale(wt, f)
    } else {
        ZERO
    };
    ContactOut {
        force,
        n_cross_ft,
        roll_torque,
        hist,
    }
}

/// Elastic energy stored in one contact (J): `½ k_n δ² + ½ k_t |ξ|²` for the linear law,
/// `(2/5) F_n δ + ½ k_t |ξ|²` for Hertz (the tangential term at the current stiffness).
pub(crate) fn elastic_energy(p: &PairParams, hertz: bool, delta: f64, r_eff: f64, hist: V3) -> f64 {
    if hertz {
        let a = (r_eff * delta).sqrt();
        let fnorm = (2.0 / 3.0) * p.kn * a * delta;
        0.4 * fnorm * delta + 0.5 * p.kt * a * norm2(hist)
    } else {
        0.5 * p.kn * delta * delta + 0.5 * p.kt * norm2(hist)
    }
}
