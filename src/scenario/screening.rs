//! The classical design checks for a scenario's structure: answered in microseconds,
//! for screening before a full simulation (the OGC process `levee-screening`).
//!
//! The structure is a flat impervious base of length `b` on the deposit's surface, the water
//! upstream and downstream of it; `ΔH` is the head difference at the design flood (the highest
//! upstream level of the scenario against the downstream level) and `h_t` the tailwater depth
//! over the ground. Each check gives its value at the design flood and the head difference at
//! which it reaches its limit (so it can be set beside the simulation's failure head):
//!
//! - **Bligh's creep ratio** `C_B = L / ΔH`, `L` the creep length (the base's length, with no
//!   cut-offs), against Bligh's safe ratio for the soil (Bligh 1910).
//! - **Lane's weighted creep ratio** `C_W = (ΣL_v + ΣL_h / 3) / ΔH` against Lane's safe ratio
//!   (Lane 1935).
//! - **Uplift under the base**, the flat-floor seepage solution on a deep homogeneous layer
//!   (Harr 1962): excess head `h(x) = (ΔH/π) arccos(2x/b)` along the base (x from its
//!   centre, upstream negative), so the uplift force per metre is `γ_w b (h_t + ΔH/2)`, set
//!   against the structure's weight (flotation).
//! - **Exit gradient at the toe** of the same solution: the mean upward gradient `h_a / D` over
//!   the soil prism of depth `D` and width `D/2` beside the toe (Terzaghi's prism), with
//!   `h(x, y) = (ΔH/π) Re arccos((x + i y)/(b/2))` at depth y (the solution continued into
//!   the ground) and `h_a` its mean along the prism's base.
//! - **Terzaghi's heave safety factor** for that prism, `FS = γ' D / (γ_w h_a) = i_c / i_m`
//!   with `i_c = (G_s − 1)(1 − n)` (Terzaghi 1943, §"failure by heave"; Terzaghi & Peck).
//!
//! The deep-layer solution is unconservative where the deposit is shallower than the base is
//! long (the flow is squeezed; the result says so in its notes). `D` is half the base length
//! unless given.

use serde::Serialize;

use super::spec::{Grading, Source};
use super::{DEPOSIT_POROSITY, Scenario, build};
use crate::constants::STANDARD_GRAVITY as G;

/// One check.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Check {
    /// Identifier.
    pub id: &'static str,
    /// Name.
    pub name: &'static str,
    /// The formula used.
    pub formula: &'static str,
    /// Where it comes from.
    pub reference: &'static str,
    /// The value at the design flood.
    pub value: f64,
    /// Its unit (`-` for a ratio).
    pub unit: &'static str,
    /// The limit it is held to (a safe ratio, a critical gradient, 1 for a safety factor).
    pub limit: f64,
    /// Whether the value is on the safe side of the limit.
    pub passes: bool,
    /// The head difference (m) at which the check reaches its limit.
    pub critical_head_difference_m: Option<f64>,
    /// The same as the upstream level over the ground (m), the simulation's `head_m`.
    pub critical_head_m: Option<f64>,
}

/// What the checks assumed.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Assumptions {
    /// Base length b (m).
    pub base_length_m: f64,
    /// Ground level over the floor (m): the deposit's surface.
    pub ground_m: f64,
    /// Deposit depth (m).
    pub deposit_depth_m: f64,
    /// Upstream level at the design flood, over the floor (m).
    pub design_upstream_level_m: f64,
    /// Downstream level over the floor (m).
    pub downstream_level_m: f64,
    /// ΔH at the design flood (m).
    pub design_head_difference_m: f64,
    /// Tailwater depth over the ground, h_t (m).
    pub tailwater_depth_m: f64,
    /// Porosity n.
    pub porosity: f64,
    /// G_s = ρ_s / ρ_w.
    pub specific_gravity: f64,
    /// Critical gradient i_c = (G_s − 1)(1 − n).
    pub critical_gradient: f64,
    /// d50 (m).
    pub d50_m: f64,
    /// The soil class the safe creep ratios are read for.
    pub soil_class: &'static str,
    /// Depth D of Terzaghi's prism (m).
    pub prism_depth_m: f64,
    /// γ_w (kN/m³).
    pub unit_weight_water_kn_m3: f64,
}

/// The screening of a scenario.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Screening {
    /// The scenario's name.
    pub scenario: String,
    /// What was assumed.
    pub assumptions: Assumptions,
    /// The checks.
    pub checks: Vec<Check>,
    /// The uplift profile along the base at the design flood: (x from the upstream edge m,
    /// pressure kPa relative to the atmosphere).
    pub uplift_profile_kpa: Vec<(f64, f64)>,
    /// Caveats.
    pub notes: Vec<String>,
}

/// Soil classes by d50, with Bligh's and Lane's safe creep ratios.
///
/// Bligh (1910): fine sand 15, coarse sand 12, gravel and sand 9, boulders with gravel and
/// sand 4–6 (5 here); very fine sand or silt 18. Lane (1935): very fine sand or silt 8.5, fine
/// sand 7.0, medium sand 6.0, coarse sand 5.0, fine gravel 4.0, medium gravel 3.5, coarse
/// gravel with cobbles 3.0, boulders with some cobbles and gravel 2.5. The d50 boundaries are
/// the usual ones (0.1, 0.25, 0.5, 2, 8, 20, 64 mm).
pub fn soil_class(d50_m: f64) -> (&'static str, f64, f64) {
    let mm = d50_m * 1e3;
    match mm {
        x if x < 0.1 => ("very fine sand or silt", 18.0, 8.5),
        x if x < 0.25 => ("fine sand", 15.0, 7.0),
        x if x < 0.5 => ("medium sand", 12.0, 6.0),
        x if x < 2.0 => ("coarse sand", 12.0, 5.0),
        x if x < 8.0 => ("fine gravel", 9.0, 4.0),
        x if x < 20.0 => ("medium gravel", 9.0, 3.5),
        x if x < 64.0 => ("coarse gravel with cobbles", 9.0, 3.0),
        _ => ("boulders with cobbles and gravel", 5.0, 2.5),
    }
}

/// Excess head (over the tailwater) at `x` from the base's centre and depth `y` under the
/// surface, for a base of half-length `c` and head difference `dh`: the deep-layer flat-floor
/// solution `(ΔH/π) Re arccos((x + i y)/c)`.
pub fn excess_head(x: f64, y: f64, c: f64, dh: f64) -> f64 {
    let z = nalgebra::Complex::new(x / c, y / c);
    dh / std::f64::consts::PI * z.acos().re
}

/// Mean excess head along the base of Terzaghi's prism (depth `d`, from the toe at `c` to
/// `c + d/2`), by 64-point Gauss–Legendre quadrature in 8 panels.
pub fn prism_mean_head(c: f64, d: f64, dh: f64) -> f64 {
    // 8-point Gauss–Legendre nodes and weights on [-1, 1]
    const X: [f64; 4] = [
        0.183_434_642_495_649_8,
        0.525_532_409_916_329,
        0.796_666_477_413_626_7,
        0.960_289_856_497_536_3,
    ];
    const W: [f64; 4] = [
        0.362_683_783_378_362,
        0.313_706_645_877_887_3,
        0.222_381_034_453_374_5,
        0.101_228_536_290_376_3,
    ];
    let (a, width) = (c, 0.5 * d);
    let panels = 8;
    let h = width / panels as f64;
    let mut sum = 0.0;
    for p in 0..panels {
        let mid = a + (p as f64 + 0.5) * h;
        for k in 0..4 {
            for s in [-1.0, 1.0] {
                sum += W[k] * 0.5 * h * excess_head(mid + s * X[k] * 0.5 * h, d, c, dh);
            }
        }
    }
    sum / width
}

/// Screens a scenario's first structure; `prism_depth_m` is Terzaghi's D (half the base
/// length by default).
pub fn screen(s: &Scenario, prism_depth_m: Option<f64>) -> Result<Screening, String> {
    let sp = &s.spec;
    let st = sp
        .structures
        .first()
        .ok_or("the screening checks are for a structure, and the scenario has none")?;
    let a = assumptions(s, st, prism_depth_m)?;
    let checks = checks(&a, st);
    let (b, c, dh, h_t, gamma_w) = (
        a.base_length_m,
        0.5 * a.base_length_m,
        a.design_head_difference_m,
        a.tailwater_depth_m,
        a.unit_weight_water_kn_m3,
    );
    let uplift_profile_kpa = (0..=10)
        .map(|k| {
            let x = b * k as f64 / 10.0;
            let h = excess_head(x - c, 0.0, c, dh);
            (x, gamma_w * (h_t + h))
        })
        .collect();
    let mut notes = vec![format!(
        "porosity {} (the deposit's packing assumed by levee), G_s {:.3}, d50 {:.2} mm ({})",
        a.porosity,
        a.specific_gravity,
        a.d50_m * 1e3,
        a.soil_class
    )];
    let depth_below = a.ground_m;
    if depth_below < b {
        notes.push(format!(
            "the deposit ({depth_below} m) is shallower than the base is long ({b} m): the \
             deep-layer solution underestimates the exit gradient and the uplift near the toe"
        ));
    }
    if sp.structures.len() > 1 {
        notes.push("only the first structure is screened".into());
    }
    Ok(Screening {
        scenario: sp.name.clone(),
        assumptions: a,
        checks,
        uplift_profile_kpa,
        notes,
    })
}

/// What the checks assume for the scenario's first structure `st`: the design flood, the
/// tailwater, the soil's porosity, specific gravity and class, and Terzaghi's prism.
fn assumptions(
    s: &Scenario,
    st: &super::spec::Structure,
    prism_depth_m: Option<f64>,
) -> Result<Assumptions, String> {
    let sp = &s.spec;
    let Source::Deposit { depth_m, .. } = &sp.soil.source else {
        return Err("the screening checks need a deposit (soil.source.kind = deposit)".into());
    };
    let ground = *depth_m;
    let rho_w = sp.pore_fluid.density_kg_m3;
    let rho_g = rho_w * G;
    let gamma_w = rho_g / 1e3;
    let upstream = sp
        .water_levels
        .get("upstream")
        .or_else(|| sp.water_levels.values().find(|w| w.varies()))
        .ok_or("the screening checks need an upstream water level")?;
    let downstream = sp
        .water_levels
        .get("downstream")
        .ok_or("the screening checks need a downstream water level (water_levels.downstream)")?;
    let design_up = match &upstream.hydrograph {
        Some(h) => h
            .iter()
            .map(|p| p.level_m)
            .fold(upstream.initial_m, f64::max),
        None => upstream.max_m.unwrap_or(upstream.initial_m),
    };
    let down = downstream.initial_m;
    let dh = design_up - down;
    if dh <= 0.0 {
        return Err(format!(
            "the upstream level at the design flood ({design_up} m) is not above the downstream level ({down} m): no seepage to check"
        ));
    }
    let h_t = (down - ground).max(0.0);
    let b = st.length_m;
    let c = 0.5 * b;
    let d = prism_depth_m.unwrap_or(c);
    if d.is_nan() || d <= 0.0 {
        return Err(format!("prism_depth_m {d} must be positive"));
    }
    let n = DEPOSIT_POROSITY;
    let gs = sp.soil.density_kg_m3 / rho_w;
    let i_c = (gs - 1.0) * (1.0 - n);
    let d50 = match &sp.soil.grading {
        Grading::Single { diameter_m } => *diameter_m,
        g => build::median_diameter(g),
    };
    Ok(Assumptions {
        base_length_m: b,
        ground_m: ground,
        deposit_depth_m: ground,
        design_upstream_level_m: design_up,
        downstream_level_m: down,
        design_head_difference_m: dh,
        tailwater_depth_m: h_t,
        porosity: n,
        specific_gravity: gs,
        critical_gradient: i_c,
        d50_m: d50,
        soil_class: soil_class(d50).0,
        prism_depth_m: d,
        unit_weight_water_kn_m3: gamma_w,
    })
}

/// The checks of structure `st` under the assumptions `a`, each with its value at the design
/// flood, its limit, the head at which it reaches it, the formula and the reference.
fn checks(a: &Assumptions, st: &super::spec::Structure) -> Vec<Check> {
    let (b, c, dh, h_t) = (
        a.base_length_m,
        0.5 * a.base_length_m,
        a.design_head_difference_m,
        a.tailwater_depth_m,
    );
    let (gamma_w, i_c, d) = (
        a.unit_weight_water_kn_m3,
        a.critical_gradient,
        a.prism_depth_m,
    );
    let (_, bligh_c, lane_c) = soil_class(a.d50_m);
    let head = |dhc: f64| dhc + h_t;
    let mut checks = Vec::new();
    // Bligh: creep length = base length (no cut-offs)
    let c_b = b / dh;
    checks.push(Check {
        id: "bligh_creep_ratio",
        name: "Bligh's creep ratio",
        formula: "C_B = L / ΔH, L = base length (no cut-offs)",
        reference: "Bligh, W. G. (1910). Dams, barrages and weirs on porous foundations. \
                    Engineering News 64, 708–710",
        value: c_b,
        unit: "-",
        limit: bligh_c,
        passes: c_b >= bligh_c,
        critical_head_difference_m: Some(b / bligh_c),
        critical_head_m: Some(head(b / bligh_c)),
    });
    // Lane: horizontal contact counts a third
    let l_w = b / 3.0;
    let c_w = l_w / dh;
    checks.push(Check {
        id: "lane_weighted_creep_ratio",
        name: "Lane's weighted creep ratio",
        formula: "C_W = (ΣL_v + ΣL_h / 3) / ΔH, ΣL_h = base length, ΣL_v = 0",
        reference: "Lane, E. W. (1935). Security from under-seepage: masonry dams on earth \
                    foundations. Transactions ASCE 100, 1235–1272",
        value: c_w,
        unit: "-",
        limit: lane_c,
        passes: c_w >= lane_c,
        critical_head_difference_m: Some(l_w / lane_c),
        critical_head_m: Some(head(l_w / lane_c)),
    });
    // uplift: flat floor on a deep layer, mean excess head ΔH/2
    let uplift = gamma_w * b * (h_t + 0.5 * dh);
    let weight = st.density_kg_m3 * G * b * st.height_m / 1e3;
    let fs_up = weight / uplift;
    let dh_up = 2.0 * (weight / (gamma_w * b) - h_t);
    checks.push(Check {
        id: "uplift_force",
        name: "Uplift under the base (flat-floor seepage solution) against the structure's weight",
        formula: "U = γ_w b (h_t + ΔH/2), from h(x) = (ΔH/π) arccos(2x/b); FS = W / U, \
                  W = ρ_s g b h_s",
        reference: "Harr, M. E. (1962). Groundwater and Seepage. McGraw-Hill",
        value: uplift,
        unit: "kN/m",
        limit: weight,
        passes: fs_up > 1.0,
        critical_head_difference_m: (dh_up > 0.0).then_some(dh_up),
        critical_head_m: (dh_up > 0.0).then_some(head(dh_up)),
    });
    // exit gradient and Terzaghi's heave factor over the prism beside the toe
    let h_a = prism_mean_head(c, d, dh);
    let i_m = h_a / d;
    checks.push(Check {
        id: "exit_gradient",
        name: "Exit gradient at the toe (mean over Terzaghi's prism, flat-floor solution)",
        formula: "i = h_a / D, h_a the mean of h(x, D) = (ΔH/π) Re arccos((x + iD)/(b/2)) \
                  over b/2 ≤ x ≤ b/2 + D/2; limit i_c = (G_s − 1)(1 − n)",
        reference: "Harr, M. E. (1962). Groundwater and Seepage, McGraw-Hill; Terzaghi, K. (1943). \
                    Theoretical Soil Mechanics, Wiley",
        value: i_m,
        unit: "-",
        limit: i_c,
        passes: i_m < i_c,
        critical_head_difference_m: Some(dh * i_c / i_m),
        critical_head_m: Some(head(dh * i_c / i_m)),
    });
    let fs_t = i_c * d / h_a;
    checks.push(Check {
        id: "terzaghi_heave_safety_factor",
        name: "Terzaghi's heave safety factor at the toe",
        formula: "FS = γ' D / (γ_w h_a) = i_c D / h_a, prism D deep and D/2 wide beside the toe",
        reference: "Terzaghi, K. (1943). Theoretical Soil Mechanics, Wiley; Terzaghi, K. & \
                    Peck, R. B. (1967). Soil Mechanics in Engineering Practice, Wiley",
        value: fs_t,
        unit: "-",
        limit: 1.0,
        passes: fs_t > 1.0,
        critical_head_difference_m: Some(dh * fs_t),
        critical_head_m: Some(head(dh * fs_t)),
    });

    checks
}
