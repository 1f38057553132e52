//! The screening checks against hand-computed textbook cases, and the synchronous
//! OGC process `levee-screening`.
//!
//! The case is the paper's structure (El Shamy's Table 1, the `el-shamy` example): a base of
//! b = 5 m and 6.5 m height at 2,000 kg/m³ on a 9.7 m deposit of 2,650 kg/m³ grains (d50 5.5 mm,
//! fine gravel), tailwater 10.7 m (h_t = 1 m over the ground), upstream up to 16.7 m: ΔH = 6 m.

use std::time::{Duration, Instant};

use levee::scenario::screening::{self, excess_head, prism_mean_head};
use levee::scenario::{Limits, Scenario};
use serde_json::{Value, json};

use crate::service::{Server, scratch};

fn el_shamy() -> Value {
    let p = format!("{}/api/examples/el-shamy.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn parse(v: &Value) -> Scenario {
    Scenario::parse(&serde_json::to_vec(v).unwrap(), &Limits::default()).unwrap()
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * b.abs().max(1e-300)
}

/// Re arccos(a + ib) by Abramowitz & Stegun 4.4.37: arccos(β), β = (√((a+1)² + b²) −
/// √((a−1)² + b²)) / 2; an independent route to the flat-floor head.
fn re_acos(a: f64, b: f64) -> f64 {
    let beta = (((a + 1.0).powi(2) + b * b).sqrt() - ((a - 1.0).powi(2) + b * b).sqrt()) / 2.0;
    beta.clamp(-1.0, 1.0).acos()
}

#[test]
fn creep_ratios_and_uplift_by_hand() {
    let r = screening::screen(&parse(&el_shamy()), None).unwrap();
    let a = &r.assumptions;
    assert_eq!(a.base_length_m, 5.0);
    assert!(close(a.design_head_difference_m, 6.0, 1e-12));
    assert!(close(a.tailwater_depth_m, 1.0, 1e-12));
    assert_eq!(a.soil_class, "fine gravel", "d50 {} m", a.d50_m);
    assert!((a.d50_m - 5.5e-3).abs() < 0.1e-3, "d50 {} m", a.d50_m);
    let check = |id: &str| r.checks.iter().find(|c| c.id == id).unwrap().clone();

    // Bligh: C = 5 / 6, against 9 for gravel and sand; critical ΔH = 5/9 m
    let b = check("bligh_creep_ratio");
    assert!(close(b.value, 5.0 / 6.0, 1e-12) && b.limit == 9.0 && !b.passes);
    assert!(close(
        b.critical_head_difference_m.unwrap(),
        5.0 / 9.0,
        1e-12
    ));
    assert!(close(b.critical_head_m.unwrap(), 1.0 + 5.0 / 9.0, 1e-12));
    // Lane: C_W = (5/3) / 6, against 4.0 for fine gravel; critical ΔH = 5/12 m
    let l = check("lane_weighted_creep_ratio");
    assert!(close(l.value, 5.0 / 18.0, 1e-12) && l.limit == 4.0 && !l.passes);
    assert!(close(
        l.critical_head_difference_m.unwrap(),
        5.0 / 12.0,
        1e-12
    ));
    // uplift: γ_w b (h_t + ΔH/2) = 9.81 × 5 × 4 = 196.2 kN/m against W = 2000 × 9.81 × 5 ×
    // 6.5 / 1000 = 637.65 kN/m; flotation at 2 (637.65 / 49.05 − 1) = 24 m
    let u = check("uplift_force");
    assert!(close(u.value, 196.2, 1e-12), "{}", u.value);
    assert!(close(u.limit, 637.65, 1e-12) && u.passes);
    assert!(close(u.critical_head_difference_m.unwrap(), 24.0, 1e-12));
    // the profile: the upstream edge carries h_t + ΔH (68.67 kPa), the centre h_t + ΔH/2
    // (39.24 kPa), the downstream edge h_t (9.81 kPa); a tenth in from the downstream edge
    // arccos(0.8) / π of ΔH
    let p = &r.uplift_profile_kpa;
    assert_eq!(p.len(), 11);
    assert!(close(p[0].1, 68.67, 1e-12) && close(p[5].1, 39.24, 1e-12));
    assert!(close(p[10].1, 9.81, 1e-12));
    let want9 = 9.81 * (1.0 + 6.0 * 0.8f64.acos() / std::f64::consts::PI);
    assert!(close(p[9].1, want9, 1e-12), "{} vs {want9}", p[9].1);
    for c in &r.checks {
        assert!(!c.reference.is_empty() && !c.formula.is_empty(), "{}", c.id);
    }
}

#[test]
fn exit_gradient_and_terzaghi_heave_by_hand() {
    // the head one half-base deep under the toe: (ΔH/π) arccos((√5 − 1)/2) = 0.28793 ΔH
    let h = excess_head(2.5, 2.5, 2.5, 6.0);
    let by_hand = 6.0 * ((5f64.sqrt() - 1.0) / 2.0).acos() / std::f64::consts::PI;
    assert!(close(h, by_hand, 1e-12), "{h} vs {by_hand}");
    assert!(close(by_hand, 1.727_58, 1e-5), "{by_hand}");
    // under the centre line the head is ΔH/2 at any depth (symmetry)
    assert!(close(excess_head(0.0, 7.0, 2.5, 6.0), 3.0, 1e-12));

    // the prism's mean head by an independent trapezoid rule on A&S 4.4.37
    let (c, d, dh) = (2.5, 2.5, 6.0);
    let n = 20_000;
    let w = 0.5 * d;
    let mut sum = 0.0;
    for k in 0..=n {
        let x = c + w * k as f64 / n as f64;
        let f = dh / std::f64::consts::PI * re_acos(x / c, d / c);
        sum += if k == 0 || k == n { 0.5 * f } else { f };
    }
    let h_a = sum / n as f64;
    assert!(
        close(prism_mean_head(c, d, dh), h_a, 1e-8),
        "{} vs {h_a}",
        prism_mean_head(c, d, dh)
    );

    let r = screening::screen(&parse(&el_shamy()), None).unwrap();
    let i_c = (2.65 - 1.0) * (1.0 - 0.4);
    assert!(close(r.assumptions.critical_gradient, i_c, 1e-12));
    assert_eq!(r.assumptions.prism_depth_m, 2.5, "half the base by default");
    let e = r.checks.iter().find(|c| c.id == "exit_gradient").unwrap();
    assert!(close(e.value, h_a / d, 1e-8));
    let t = r
        .checks
        .iter()
        .find(|c| c.id == "terzaghi_heave_safety_factor")
        .unwrap();
    assert!(close(t.value, i_c * d / h_a, 1e-8), "FS {}", t.value);
    // FS is inversely proportional to ΔH: it reaches 1 at ΔH × FS
    assert!(close(
        t.critical_head_difference_m.unwrap(),
        6.0 * t.value,
        1e-12
    ));
    eprintln!(
        "el-shamy screening: exit gradient {:.3}, Terzaghi FS {:.3}, heave at ΔH {:.2} m",
        e.value,
        t.value,
        t.critical_head_difference_m.unwrap()
    );
    // a deeper prism sees a smaller mean gradient
    let deep = screening::screen(&parse(&el_shamy()), Some(5.0)).unwrap();
    let e2 = deep
        .checks
        .iter()
        .find(|c| c.id == "exit_gradient")
        .unwrap();
    assert!(e2.value < e.value);
}

#[test]
fn soil_classes_follow_bligh_and_lane() {
    assert_eq!(
        screening::soil_class(0.05e-3),
        ("very fine sand or silt", 18.0, 8.5)
    );
    assert_eq!(screening::soil_class(0.2e-3), ("fine sand", 15.0, 7.0));
    assert_eq!(screening::soil_class(0.3e-3), ("medium sand", 12.0, 6.0));
    assert_eq!(screening::soil_class(1e-3), ("coarse sand", 12.0, 5.0));
    assert_eq!(screening::soil_class(5e-3), ("fine gravel", 9.0, 4.0));
    assert_eq!(
        screening::soil_class(0.1),
        ("boulders with cobbles and gravel", 5.0, 2.5)
    );
}

/// The synchronous process answers in milliseconds with the five checks; a scenario without a
/// structure gets a 400 that says why.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn screening_process_answers_synchronously() {
    let dir = scratch("screening");
    let srv = Server::start(&dir, None, 0).await;
    let c = reqwest::Client::new();
    let url = format!("{}/processes/levee-screening/execution", srv.base);
    let (_, d) = crate::service::get(&c, &format!("{}/processes/levee-screening", srv.base)).await;
    assert_eq!(d["jobControlOptions"], json!(["sync-execute"]));
    assert!(d["inputs"]["prism_depth_m"].is_object());
    // warm up the connection, then time one
    let body = json!({ "inputs": { "scenario": el_shamy() } });
    c.post(&url).json(&body).send().await.unwrap();
    let t = Instant::now();
    let r = c.post(&url).json(&body).send().await.unwrap();
    let took = t.elapsed();
    assert_eq!(r.status().as_u16(), 200);
    let v: Value = r.json().await.unwrap();
    eprintln!(
        "levee-screening answered in {:.1} ms",
        took.as_secs_f64() * 1e3
    );
    assert!(took < Duration::from_millis(100), "{took:?}");
    let ids: Vec<&str> = v["screening"]["checks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["id"].as_str().unwrap())
        .collect();
    assert_eq!(
        ids,
        [
            "bligh_creep_ratio",
            "lane_weighted_creep_ratio",
            "uplift_force",
            "exit_gradient",
            "terzaghi_heave_safety_factor"
        ]
    );
    let u = v["screening"]["checks"][2]["value"].as_f64().unwrap();
    assert!(close(u, 196.2, 1e-12), "{u}");

    let r = c
        .post(&url)
        .json(&json!({ "inputs": { "scenario": el_shamy(), "prism_depth_m": -1 } }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 400);
    let e = r.text().await.unwrap();
    assert!(e.contains("/inputs/prism_depth_m"), "{e}");
    let mut none = el_shamy();
    none["structures"] = json!([]);
    let r = c
        .post(&url)
        .json(&json!({ "inputs": { "scenario": none } }))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 400);
    let e = r.text().await.unwrap();
    assert!(
        e.contains("for a structure, and the scenario has none"),
        "{e}"
    );
    srv.shutdown().await;
}
