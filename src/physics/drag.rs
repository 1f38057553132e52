//! Interphase drag laws (DESIGN §2.3), all in one form: the drag per unit volume of mixture is
//! `f = β (u − v_s)`, with `u` the interstitial fluid velocity (superficial velocity / n) and
//! `v_s` the solid velocity, and the drag on one particle of volume `V_p` is `f V_p / (1 − n)`
//! ("model A": the particle also feels `−V_p ∇p`).
//!
//! Symbols: `n` porosity (–), `d` particle diameter (m), `ρ` fluid density (kg/m³), `μ` dynamic
//! viscosity (Pa·s), `u_r = |u − v_s|` slip speed (m/s), `φ = 1 − n` solid fraction,
//! `Re = ρ n d u_r / μ` the particle Reynolds number of the superficial slip.
//!
//! Every law's β contains the factor `(1 − n)`: [`DragLaw::beta_per_solid`] returns
//! `β / (1 − n)`, which stays finite where a cell holds almost no solid, and is what the force on
//! one particle needs (`F_p = V_p · β/(1 − n) · (u − v_s)`).

/// A drag closure. The default is Ergun's, as in the reference paper.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum DragLaw {
    /// Ergun (1952), packed beds: `β = 150 μ φ² / (n d²) + 1.75 ρ φ u_r / d`, so that a fixed
    /// bed gives `Δp/L = 150 μ U φ² / (n³ d²) + 1.75 ρ U² φ / (n³ d)` for the superficial
    /// velocity `U`. Valid for dense beds (n below about 0.8); it has no Stokes limit as n → 1
    /// (the viscous term vanishes), so it is wrong for dilute suspensions and single grains.
    #[default]
    Ergun,
    /// Gidaspow (1994): Ergun for n ≤ 0.8, Wen & Yu (1966) above:
    /// `β = ¾ C_d ρ n φ u_r / d · n^−2.65`, `C_d = 24/Re (1 + 0.15 Re^0.687)` for Re ≤ 1000 and
    /// 0.44 above. Valid over the whole porosity range (with a jump at the switch).
    Gidaspow,
    /// Di Felice (1994): `F_p = ⅛ C_d ρ π d² n^(2−χ) u_r u_r`, `C_d = (0.63 + 4.8/√Re)²`,
    /// `χ = 3.7 − 0.65 exp(−(1.5 − log10 Re)²/2)`; as an exchange coefficient
    /// `β = ¾ C_d ρ n^(2−χ) φ u_r / d`. Fitted to fluidised and sedimenting suspensions over
    /// 0.01 < Re < 1e4, n from about 0.4 to 1.
    DiFelice,
    /// Koch & Hill (2001), lattice-Boltzmann fits for random arrays (Re up to about 100):
    /// `F0 = [1 + 3√(φ/2) + (135/64) φ ln φ + 16.14 φ] / [1 + 0.681 φ − 8.48 φ² + 8.16 φ³]` for
    /// φ < 0.4, else `10 φ / n³`; `F3 = 0.0673 + 0.212 φ + 0.0232 / n⁵`; `F = n (F0 + ½ F3 Re)`;
    /// `β = 18 μ n φ F / d²`. Its dense limit is Carman–Kozeny (180 instead of 150).
    KochHill,
    /// Beetstra, van der Hoef & Kuipers (2007), lattice-Boltzmann fits for monodisperse and
    /// bidisperse arrays, 0.1 < φ < 0.6 and Re up to 1000:
    /// `F = 10 φ / n² + n² (1 + 1.5 √φ) + 0.413 Re / (24 n²) · (1/n + 3 n φ + 8.4 Re^−0.343)
    /// / (1 + 10^(3φ) Re^(−(1+4φ)/2))`, `F_p = 3π μ n d F u_r`, so `β = 18 μ n φ F / d²`.
    Beetstra,
}

impl DragLaw {
    /// Every law, for tests and listings.
    pub const ALL: [DragLaw; 5] = [
        DragLaw::Ergun,
        DragLaw::Gidaspow,
        DragLaw::DiFelice,
        DragLaw::KochHill,
        DragLaw::Beetstra,
    ];

    /// The law's name as scenario documents spell it.
    pub fn name(self) -> &'static str {
        match self {
            DragLaw::Ergun => "ergun",
            DragLaw::Gidaspow => "gidaspow",
            DragLaw::DiFelice => "di_felice",
            DragLaw::KochHill => "koch_hill",
            DragLaw::Beetstra => "beetstra",
        }
    }

    /// `β / (1 − n)` (kg/(m³·s)) for porosity `n`, diameter `d` (m), slip speed `ur` (m/s),
    /// fluid density `rho` (kg/m³) and viscosity `mu` (Pa·s). Zero for `d = 0` (no solid).
    pub fn beta_per_solid(self, n: f64, d: f64, ur: f64, rho: f64, mu: f64) -> f64 {
        if d <= 0.0 {
            return 0.0;
        }
        let phi = (1.0 - n).max(0.0);
        let re = rho * n * d * ur / mu;
        match self {
            DragLaw::Ergun => ergun(n, phi, d, ur, rho, mu),
            DragLaw::Gidaspow => {
                if n <= 0.8 {
                    ergun(n, phi, d, ur, rho, mu)
                } else {
                    // ¾ C_d ρ n u_r / d · n^−2.65 with C_d Re written out, so that u_r → 0 is
                    // finite: C_d u_r = 24 μ/(ρ n d) (1 + 0.15 Re^0.687)
                    let cd_ur = if re <= 1000.0 {
                        24.0 * mu / (rho * n * d) * (1.0 + 0.15 * re.powf(0.687))
                    } else {
                        0.44 * ur
                    };
                    0.75 * cd_ur * rho * n / d * n.powf(-2.65)
                }
            }
            DragLaw::DiFelice => {
                // C_d u_r = (0.63 √u_r + 4.8 √(μ/(ρ n d)))² (finite as u_r → 0)
                let a = 0.63 * ur.sqrt() + 4.8 * (mu / (rho * n * d)).sqrt();
                let cd_ur = a * a;
                let lre = re.max(1e-300).log10();
                let chi = 3.7 - 0.65 * (-(1.5 - lre).powi(2) / 2.0).exp();
                0.75 * cd_ur * rho * n.powf(2.0 - chi) / d
            }
            DragLaw::KochHill => {
                let f0 = if phi < 0.4 {
                    let num = 1.0
                        + 3.0 * (phi / 2.0).sqrt()
                        + (135.0 / 64.0) * phi * if phi > 0.0 { phi.ln() } else { 0.0 }
                        + 16.14 * phi;
                    let den = 1.0 + 0.681 * phi - 8.48 * phi * phi + 8.16 * phi.powi(3);
                    num / den
                } else {
                    10.0 * phi / n.powi(3)
                };
                let f3 = 0.0673 + 0.212 * phi + 0.0232 / n.powi(5);
                let f = n * (f0 + 0.5 * f3 * re);
                18.0 * mu * n * f / (d * d)
            }
            DragLaw::Beetstra => {
                let mut f = 10.0 * phi / (n * n) + n * n * (1.0 + 1.5 * phi.sqrt());
                if re > 0.0 {
                    f += 0.413 * re / (24.0 * n * n)
                        * (1.0 / n + 3.0 * n * phi + 8.4 * re.powf(-0.343))
                        / (1.0 + 10f64.powf(3.0 * phi) * re.powf(-(1.0 + 4.0 * phi) / 2.0));
                }
                18.0 * mu * n * f / (d * d)
            }
        }
    }

    /// The drag on one particle of diameter `d` at slip speed `ur` in a suspension of porosity
    /// `n` (N): `β/(1 − n) · V_p · u_r`.
    pub fn particle_drag(self, n: f64, d: f64, ur: f64, rho: f64, mu: f64) -> f64 {
        let vp = std::f64::consts::PI / 6.0 * d * d * d;
        self.beta_per_solid(n, d, ur, rho, mu) * vp * ur
    }
}

fn ergun(n: f64, phi: f64, d: f64, ur: f64, rho: f64, mu: f64) -> f64 {
    150.0 * mu * phi / (n * d * d) + 1.75 * rho * ur / d
}
