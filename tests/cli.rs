//! The command line contract of DESIGN §3.1 (`levee bench dem`).

fn levee(args: &[&str]) -> std::process::Output {
    crate::common::levee()
        .args(args)
        .output()
        .expect("runs levee")
}

/// `levee bench dem --json` prints one JSON line with the documented fields, and its state hash
/// is the same at 1 and 2 threads.
#[test]
fn bench_dem_json_has_the_documented_fields() {
    let run = |threads: &str| {
        let out = levee(&[
            "bench",
            "dem",
            "--particles",
            "1500",
            "--steps",
            "60",
            "--threads",
            threads,
            "--json",
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let text = String::from_utf8(out.stdout).unwrap();
        assert_eq!(text.lines().count(), 1, "one line: {text}");
        serde_json::from_str::<serde_json::Value>(&text).unwrap()
    };
    let v = run("1");
    for key in [
        "particles",
        "steps",
        "threads",
        "wall_s",
        "particle_steps_per_s",
        "state_hash",
        "kinetic_energy_j",
        "contacts_per_particle",
        "neighbor_rebuilds",
        "neighbor_s",
        "contact_s",
        "integrate_s",
    ] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    assert_eq!(v["particles"], 1500);
    assert_eq!(v["steps"], 60);
    assert!(v["particle_steps_per_s"].as_f64().unwrap() > 0.0);
    // released at rest: after 60 steps of free fall at 9.81 m/s² every particle moves at
    // g t = 0.02354 m/s (none has landed yet), so KE = ½ M (g t)²
    let init = levee::tools::bench::generate_init(1500, 20_240_611);
    let m_total: f64 = init
        .spheres
        .iter()
        .map(|s| 2650.0 * std::f64::consts::PI / 6.0 * s.diameter.powi(3))
        .sum();
    let expected = 0.5 * m_total * (9.81f64 * 60.0 * 2e-5).powi(2);
    let ke = v["kinetic_energy_j"].as_f64().unwrap();
    assert!(
        (ke - expected).abs() < 1e-9 * expected,
        "kinetic energy {ke}, free fall {expected}"
    );
    assert_eq!(v["state_hash"], run("2")["state_hash"]);
}

/// `levee bench dem --against N` steps two lattices in turn, `--slice` steps at a time: each
/// world ends bitwise where a run of its own ends (the turns split its steps, nothing else),
/// and the ratio is that of the two rates it reports.
#[test]
fn bench_dem_against_steps_two_worlds_in_turn() {
    let json = |args: &[&str]| {
        let out = levee(args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_str::<serde_json::Value>(&String::from_utf8(out.stdout).unwrap()).unwrap()
    };
    let single = |n: &str| {
        json(&[
            "bench",
            "dem",
            "--particles",
            n,
            "--steps",
            "70",
            "--gravity",
            "981",
            "--json",
        ])
    };
    let pair = json(&[
        "bench",
        "dem",
        "--particles",
        "1200",
        "--against",
        "2600",
        "--slice",
        "25",
        "--steps",
        "70",
        "--gravity",
        "981",
        "--json",
    ]);
    assert_eq!(pair["slice"], 25);
    let w = pair["worlds"].as_array().unwrap();
    assert_eq!(w.len(), 2);
    for (r, n) in w.iter().zip(["1200", "2600"]) {
        let alone = single(n);
        assert_eq!(r["particles"], alone["particles"]);
        assert_eq!(r["steps"], 70);
        assert_eq!(r["state_hash"], alone["state_hash"], "{n} particles");
        assert_eq!(r["neighbor_rebuilds"], alone["neighbor_rebuilds"]);
    }
    let rate = |r: &serde_json::Value| r["particle_steps_per_s"].as_f64().unwrap();
    let ratio = pair["ratio"].as_f64().unwrap();
    let expected = rate(&w[1]) / rate(&w[0]);
    assert!(
        (ratio - expected).abs() <= 1e-12 * expected,
        "{ratio} against {expected}"
    );
    let bad = levee(&["bench", "dem", "--against", "100", "--slice", "0"]);
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("--slice"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
}

/// A malformed initial state is refused with the line and the reason.
#[test]
fn bench_dem_rejects_a_bad_init_file() {
    let dir = std::env::temp_dir().join(format!("levee-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("bad.csv");
    std::fs::write(
        &f,
        "id,x,y,z,d\n1,0.1,0.02,0.01,0.005\n2,0.2,zero,0.01,0.005\n",
    )
    .unwrap();
    let out = levee(&[
        "bench",
        "dem",
        "--init",
        f.to_str().unwrap(),
        "--steps",
        "1",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 3") && err.contains("field y"), "{err}");
}

/// `levee bench fluid --json` reports the solve on the paper's grid, converged within the
/// issue's 100 iterations; a malformed `--grid` is refused with a message naming the option.
#[test]
fn bench_fluid_json_and_bad_grid() {
    let out = levee(&["bench", "fluid", "--steps", "3", "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["fluid_cells"], 44 * 3 * 8);
    let max_it = v["max_solver_iterations"].as_u64().unwrap();
    assert!((1..=100).contains(&max_it), "iterations {max_it}");
    assert!(v["seconds_per_step"].as_f64().unwrap() > 0.0);
    let bad = levee(&["bench", "fluid", "--grid", "44,3"]);
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("--grid"), "{err}");
}
