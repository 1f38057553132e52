//! Centrifuge scaling (DESIGN §2.4): a model at N g with an N-times viscous pore fluid.
//! Model = prototype × factor: length 1/N; stress, pore pressure, gradient, density and seepage
//! velocity 1; acceleration N; time 1/N (dynamic and, with the viscous fluid, seepage time);
//! force 1/N²; mass 1/N³. Grains are not scaled.

use std::fmt::Write;

use super::Scenario;

/// The scaling of one model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scaling {
    /// N.
    pub n: f64,
}

/// One row of the factor table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Factor {
    /// Quantity.
    pub quantity: &'static str,
    /// Model value / prototype value.
    pub model_over_prototype: f64,
}

impl Scaling {
    /// Scaling for N g.
    pub fn new(n: f64) -> Self {
        Scaling { n }
    }

    /// The factor table written into every output's metadata.
    pub fn table(&self) -> Vec<Factor> {
        let n = self.n;
        [
            ("length", 1.0 / n),
            ("time", 1.0 / n),
            ("acceleration", n),
            ("velocity (seepage, with the N-times viscous fluid)", 1.0),
            ("stress and pore pressure", 1.0),
            ("hydraulic gradient", 1.0),
            ("density", 1.0),
            ("force", 1.0 / (n * n)),
            ("mass", 1.0 / (n * n * n)),
            ("pressure rise rate", n),
        ]
        .into_iter()
        .map(|(quantity, model_over_prototype)| Factor {
            quantity,
            model_over_prototype,
        })
        .collect()
    }

    /// Prototype length to model (m).
    pub fn length_to_model(&self, x: f64) -> f64 {
        x / self.n
    }

    /// Model length to prototype (m).
    pub fn length_to_prototype(&self, x: f64) -> f64 {
        x * self.n
    }

    /// Prototype time to model (s).
    pub fn time_to_model(&self, t: f64) -> f64 {
        t / self.n
    }

    /// Model time to prototype (s).
    pub fn time_to_prototype(&self, t: f64) -> f64 {
        t * self.n
    }

    /// Prototype pressure rate to model (Pa/s).
    pub fn rate_to_model(&self, r: f64) -> f64 {
        r * self.n
    }
}

/// The report `levee validate` prints: the factor table and every scaled input, model and
/// prototype side by side.
pub fn report(s: &Scenario) -> String {
    let sc = &s.scaling;
    let sp = &s.spec;
    let mut o = String::new();
    let _ = writeln!(o, "scenario {:?}: valid", sp.name);
    let _ = writeln!(o, "centrifuge: {} g (model = prototype × factor)", sc.n);
    for f in sc.table() {
        let _ = writeln!(o, "  {:<52} {:.6e}", f.quantity, f.model_over_prototype);
    }
    let _ = writeln!(o, "{:<36} {:>14} {:>14}", "input", "prototype", "model");
    let mut row = |name: &str, proto: f64, model: f64| {
        let _ = writeln!(o, "{name:<36} {proto:>14.6} {model:>14.6}");
    };
    let d = &sp.domain;
    row(
        "domain length (m)",
        d.length_m,
        sc.length_to_model(d.length_m),
    );
    row("domain width (m)", d.width_m, sc.length_to_model(d.width_m));
    row(
        "domain height (m)",
        d.height_m,
        sc.length_to_model(d.height_m),
    );
    for (i, st) in sp.structures.iter().enumerate() {
        row(
            &format!("structure {i} length (m)"),
            st.length_m,
            sc.length_to_model(st.length_m),
        );
        row(
            &format!("structure {i} height (m)"),
            st.height_m,
            sc.length_to_model(st.height_m),
        );
    }
    for (name, w) in &sp.water_levels {
        row(
            &format!("level {name} initial (m)"),
            w.initial_m,
            sc.length_to_model(w.initial_m),
        );
        if let Some(m) = w.max_m {
            row(&format!("level {name} max (m)"), m, sc.length_to_model(m));
        }
        if let Some(h) = &w.hydrograph {
            let last = h.last().map_or(0.0, |p| p.time_s);
            row(
                &format!("level {name} hydrograph length (s)"),
                last,
                sc.time_to_model(last),
            );
        }
        if w.rise_rate_pa_s != 0.0 {
            row(
                &format!("level {name} rise (Pa/s)"),
                w.rise_rate_pa_s,
                sc.rate_to_model(w.rise_rate_pa_s),
            );
        }
    }
    row(
        "probe interval (s)",
        sp.probes.interval_s,
        sc.time_to_model(sp.probes.interval_s),
    );
    row(
        "particle frame interval (s)",
        sp.output.particles_interval_s,
        sc.time_to_model(sp.output.particles_interval_s),
    );
    let _ = writeln!(o, "grains: {} (model = prototype, not scaled)", s.particles);
    if let super::spec::Grading::Uniformity {
        d50_m: Some(d50), ..
    } = &sp.soil.grading
    {
        let _ = writeln!(
            o,
            "grading: median diameter by mass d50 = {:.3} mm",
            d50 * 1e3
        );
    }
    if let super::spec::Source::Deposit { depth_m, .. } = &sp.soil.source {
        let d = &sp.domain;
        let area = sc.length_to_model(d.length_m) * sc.length_to_model(d.width_m);
        let v = super::build::mean_grain_volume(&sp.soil.grading) * s.particles as f64;
        let depth = v / (1.0 - super::DEPOSIT_POROSITY) / area / sc.length_to_model(1.0);
        let _ = writeln!(
            o,
            "deposit: about {depth:.2} m deep at porosity {:.2} (asked {depth_m} m)",
            super::DEPOSIT_POROSITY
        );
    }
    let _ = writeln!(
        o,
        "DEM step: {:.3e} s model ({:.3} of the stability limit {:.3e} s); fluid step {:.3e} s model ({} DEM steps)",
        s.dem_dt_s,
        s.dem_dt_s / s.dem_dt_limit_s,
        s.dem_dt_limit_s,
        s.dem_dt_s * sp.dem.fluid_substeps as f64,
        sp.dem.fluid_substeps
    );
    if let (Some(r), Some(sc)) = (&s.inertia, &sp.dem.inertia_scaling) {
        let _ = writeln!(
            o,
            "inertia scaling: {} of {} grains ({:.1} %) finer than {:.3} mm integrate with the \
             mass of a {:.3} mm grain, adding {:.3} % to the grains' mass (at most {:.0} %); the \
             stability limit grows from {:.3e} s to {:.3e} s (x{:.2})",
            r.scaled,
            r.grains,
            100.0 * r.scaled as f64 / r.grains.max(1) as f64,
            sc.min_diameter_m * 1e3,
            sc.min_diameter_m * 1e3,
            100.0 * r.added_share,
            100.0 * super::MAX_ADDED_INERTIA,
            r.unscaled_limit_s,
            s.dem_dt_limit_s,
            s.dem_dt_limit_s / r.unscaled_limit_s
        );
    }
    let st = &sp.stages;
    let _ = writeln!(
        o,
        "preparation: local damping {}, step {}, settled when {}",
        st.settle_damping,
        match st.settle_step_fraction {
            Some(f) => format!("{:.3e} s model ({f} of the limit)", f * s.dem_dt_limit_s),
            None => "the run's".to_string(),
        },
        match st.settle_force_ratio {
            Some(r) => format!("the mean unbalanced force is under {r} of the mean contact force"),
            None => format!(
                "the mean grain speed is under {} m/s model",
                st.settle_velocity_m_s
            ),
        }
    );
    let _ = writeln!(
        o,
        "cost: at most {:.3e} DEM steps ({:.3e} particle-steps) for the stages' longest times; \
         peak memory about {}",
        s.dem_steps(),
        s.dem_steps() * (s.particles as f64 + super::budget::structure_members(sp)),
        s.memory().describe()
    );
    o
}
