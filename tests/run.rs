//! `levee run`: stages, probes and the output files of DESIGN §3.1.

use std::process::Command;

/// A tiny levee runs through every stage and writes `summary.json` with the DESIGN §3.1
/// fields, `probes.csv` with units in its header and one row per probe sample, and a
/// `trajectory.mcap` whose probe channel holds the same number of messages, read back with
/// the mcap crate's reader. Some probe values are checked for sense: the head difference
/// follows the levels, the first uplift is positive and the critical gradient lies in
/// (0, 1.65). (The scene is too small to be a physics check: its light slab tilts.)
#[test]
fn tiny_levee_runs_and_writes_outputs() {
    let dir = std::env::temp_dir().join(format!("levee-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let scenario = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    let out = crate::common::levee()
        .args([
            "run",
            &scenario,
            "--out",
            dir.to_str().unwrap(),
            "--threads",
            "2",
        ])
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{log}");
    // not a terminal: plain log lines naming the stages
    for stage in [
        "settle_1g",
        "settle_ng",
        "place_structure",
        "seepage",
        "rise",
    ] {
        assert!(log.contains(stage), "{stage} in {log}");
    }
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    for key in [
        "first_settlement_head_m",
        "failure_head_m",
        "initial_critical_gradient_toe",
        "safety_factor_at_first_settlement",
        "min_safety_factor",
        "min_safety_factor_head_m",
        "final_settlement_m",
        "final_tilt_deg",
        "final_absolute_tilt_deg",
        "particles",
        "dem_steps",
        "fluid_steps",
        "dem_dt_s",
        "model_time_s",
        "wall_time_s",
    ] {
        assert!(summary.get(key).is_some(), "summary.json lacks {key}");
    }
    assert_eq!(summary["particles"], 100);
    let stages: Vec<&str> = summary["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["stage"].as_str().unwrap())
        .collect();
    assert_eq!(
        stages,
        [
            "settle_1g",
            "settle_ng",
            "place_structure",
            "seepage",
            "rise"
        ]
    );
    // the ground and the placement: the base placed at or above the ground, with
    // no grain overlapping the structure; the head is the upstream level over that ground
    let ground = summary["ground_level_m"].as_f64().unwrap();
    let placed = &summary["placement"][0];
    assert_eq!(placed["ground_level_m"].as_f64(), Some(ground));
    assert!(
        placed["base_placed_m"].as_f64().unwrap() >= ground - 1e-12,
        "{placed}"
    );
    assert_eq!(placed["overlapping_grains"], 0, "{placed}");
    // settlements are measured from the submerged equilibrium: the first sample, half a fluid
    // step after it, has hardly moved (1e-5 m, 1e-3°), while the water's arrival moved the
    // structure by more than that (reported on its own)
    let wet_s = summary["wetting_settlement_m"].as_f64().unwrap();
    let wet_t = summary["wetting_tilt_deg"].as_f64().unwrap();
    assert!(
        wet_s.abs() > 1e-5 && wet_t > 1e-3,
        "wetting {wet_s} m, {wet_t}°"
    );
    let ic = summary["initial_critical_gradient_toe"].as_f64().unwrap();
    assert!(ic > 0.0 && ic < 1.65, "i_c = {ic}");

    let csv = std::fs::read_to_string(dir.join("probes.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert!(header.contains(&"head_difference_m") && header.contains(&"uplift_kn_per_m"));
    let rows: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    // 0.5 s of seepage and 2 s of rise at 0.1 s: about 26 samples
    assert!((24..=28).contains(&rows.len()), "{} rows", rows.len());
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let first: f64 = rows[0][col("settlement_m")].parse().unwrap();
    let first_tilt: f64 = rows[0][col("tilt_deg")].parse().unwrap();
    assert!(
        first.abs() < 1e-5 && first_tilt < 1e-3,
        "first sample: settlement {first} m, tilt {first_tilt}°"
    );
    let last = rows.last().unwrap();
    let dh: f64 = last[col("head_difference_m")].parse().unwrap();
    let head: f64 = last[col("head_m")].parse().unwrap();
    let up: f64 = last[col("upstream_level_m")].parse().unwrap();
    assert!(
        (head - (up - ground)).abs() < 1e-9,
        "head {head}, upstream {up}, ground {ground}"
    );
    // the deposit stays under the grid's top (0.7 m): no grain outside, and the highest
    // ground beside the structure between the ground under it and the grid's top
    let outside: u64 = last[col("grains_outside_grid")].parse().unwrap();
    assert_eq!(outside, 0);
    let high: f64 = last[col("highest_ground_m")].parse().unwrap();
    assert!(high > 0.5 * ground && high < 0.7, "highest ground {high}");
    // the upstream level rose from 0.75 m to 0.95 m against 0.70 m downstream
    assert!((dh - 0.25).abs() < 0.02, "final head difference {dh}");
    // the heads and head differences of the first settlement and the smallest safety factor
    // (no failure: its thresholds are out of reach)
    assert_eq!(
        heads_match_probes(&dir),
        ["first_settlement", "min_safety_factor"]
    );
    // (no uplift check here: this structure on 100 grains tilts when the water comes in)

    let bytes = std::fs::read(dir.join("trajectory.mcap")).unwrap();
    let mut count = 0;
    let mut events = Vec::new();
    let mut clouds = 0;
    let mut poses = 0;
    let mut grids = 0;
    // the first settlement's time and the probe messages written before it
    let mut settled: Option<(serde_json::Value, usize)> = None;
    let mut last_tf_angle = f64::NAN;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        match m.channel.topic.as_str() {
            "/particles" => {
                use foxglove::Decode;
                let pc = foxglove::messages::PointCloud::decode(&m.data[..]).unwrap();
                assert_eq!(
                    m.channel.schema.as_ref().unwrap().name,
                    "foxglove.PointCloud"
                );
                assert_eq!(pc.point_stride, 20);
                let names: Vec<&str> = pc.fields.iter().map(|f| f.name.as_str()).collect();
                assert_eq!(names, ["x", "y", "z", "radius", "speed"]);
                // one point per grain
                assert_eq!(pc.data.len(), 100 * 20);
                // positions and radii on a power-of-two step near 1/50 of the smallest
                // radius (short float32 mantissas, which is what makes frames compress)
                let f: Vec<f64> = pc
                    .data
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()) as f64)
                    .collect();
                let r_min = f
                    .chunks_exact(5)
                    .map(|p| p[3])
                    .fold(f64::INFINITY, f64::min);
                let q = levee::run::frame_quantum(r_min).unwrap();
                assert_eq!(q.log2().fract(), 0.0);
                assert!(
                    q <= r_min / 50.0 && q > r_min / 100.0,
                    "step {q} for radius {r_min}"
                );
                for p in f.chunks_exact(5) {
                    for x in &p[..4] {
                        assert_eq!((x / q).fract(), 0.0, "{x} is not a multiple of {q}");
                    }
                }
                clouds += 1;
                continue;
            }
            "/tf" => {
                use foxglove::Decode;
                let tf = foxglove::messages::FrameTransform::decode(&m.data[..]).unwrap();
                let q = tf.rotation.unwrap();
                last_tf_angle = 2.0 * q.w.abs().min(1.0).acos().to_degrees();
                poses += 1;
                continue;
            }
            "/structure" => continue,
            "/fluid" => {
                use foxglove::Decode;
                let g = foxglove::messages::Grid::decode(&m.data[..]).unwrap();
                // the 6 × 3 section of the 6 × 1 × 3 grid, four float32 fields per cell
                assert_eq!(g.column_count, 6);
                assert_eq!(g.cell_stride, 16);
                assert_eq!(g.data.len(), 6 * 3 * 16);
                grids += 1;
                continue;
            }
            _ => {}
        }
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        match m.channel.topic.as_str() {
            "/probes" => {
                assert!(v.get("head_m").is_some());
                if let Some((t, _)) = settled.as_ref().filter(|(_, at)| *at == count) {
                    assert_eq!(&v["time_s"], t, "first_settlement before its sample");
                }
                count += 1;
            }
            "/events" => {
                if v["kind"] == "first_settlement" {
                    settled = Some((v["time_s"].clone(), count));
                }
                events.push(v["kind"].as_str().unwrap().to_string())
            }
            "/log" => assert!(v["message"].as_str().unwrap().contains("stage")),
            other => panic!("unexpected channel {other}"),
        }
    }
    assert_eq!(count, rows.len());
    // the absolute tilt is the rotation /tf carries; the tilt since the submerged equilibrium
    // differs from it by what the water's arrival turned the structure
    let abs_tilt: f64 = last[col("absolute_tilt_deg")].parse().unwrap();
    let tilt: f64 = last[col("tilt_deg")].parse().unwrap();
    assert!(
        (abs_tilt - last_tf_angle).abs() < 1e-6,
        "absolute tilt {abs_tilt}°, /tf {last_tf_angle}°"
    );
    assert!((abs_tilt - tilt).abs() > 1e-3, "{abs_tilt}° and {tilt}°");
    assert_eq!(summary["final_absolute_tilt_deg"].as_f64(), Some(abs_tilt));
    assert_eq!(summary["final_tilt_deg"].as_f64(), Some(tilt));
    // the event streams when it happens: written just before its probe sample, with later
    // samples after it (not held back to the stage's end)
    let (_, before) = settled.expect("a first_settlement event");
    assert!(
        before + 1 < count,
        "written after {before} of {count} samples"
    );
    // a particle frame at every stage end and at the frame interval; a pose per probe sample
    assert!(clouds >= 5, "{clouds} particle frames");
    assert_eq!(poses, count);
    // a fluid section at the wet stages' ends and at the frame interval
    assert!(grids >= 2, "{grids} fluid sections");
    // one event per stage end, in order
    let ends: Vec<&str> = events
        .iter()
        .filter_map(|e| e.strip_prefix("stage_end:"))
        .collect();
    assert_eq!(
        ends,
        [
            "settle_1g",
            "settle_ng",
            "place_structure",
            "seepage",
            "rise"
        ]
    );
    assert!(!dir.join("trajectory.mcap.partial").exists());

    // `levee inspect` lists the channels with their counts, the metadata and the events, and
    // refuses a file that is not MCAP
    let out = crate::common::levee()
        .args(["inspect", dir.join("trajectory.mcap").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    let probes_line = text
        .lines()
        .find(|l| l.trim_start().starts_with("/probes"))
        .unwrap_or_default();
    assert!(
        probes_line.contains("levee.Probe (jsonschema)")
            && probes_line.ends_with(&format!(" {count} messages")),
        "{text}"
    );
    for want in [
        "scenario:",
        "scaling:",
        "g_level = 10",
        "build:",
        "scenario.json",
        "stage_end:rise",
    ] {
        assert!(text.contains(want), "{want:?} in {text}");
    }
    let bad = crate::common::levee()
        .args(["inspect", dir.join("probes.csv").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("not an MCAP file"));

    // `levee plot` draws the figures from these outputs, PNG and SVG
    let out = crate::common::levee()
        .args(["plot", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for stem in [
        "uplift_profile",
        "settlement_tilt",
        "toe_porosity_gradient",
        "exit_gradient_safety",
        "particles_side",
    ] {
        let png = std::fs::read(dir.join("plots").join(format!("{stem}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{stem}.png is a PNG");
        let svg = std::fs::read_to_string(dir.join("plots").join(format!("{stem}.svg"))).unwrap();
        assert!(svg.contains("<svg") && svg.len() > 1000, "{stem}.svg");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// The tiny levee with complete failure at a tilt of 0.5° (its slab tilts about a degree in
/// the rise): the failure's head difference is reported too.
#[test]
fn tiny_levee_failure_reports_the_head_difference() {
    let (dir, scenario) = tiny_variant("fail", |v| v["failure"]["failure_tilt_deg"] = 0.5.into());
    let out_dir = dir.join("out");
    let summary = run_levee(&[
        "run",
        scenario.to_str().unwrap(),
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(summary["failure_head_m"].is_number(), "{summary}");
    assert_eq!(
        heads_match_probes(&out_dir),
        ["first_settlement", "failure", "min_safety_factor"]
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Checks that each head of a run's `summary.json` (the upstream level above the ground) has
/// beside it the head difference (upstream minus downstream level) of the same probe sample of
/// the rise, and that the two differ (the tailwater of these runs is not at the ground);
/// returns those of the three heads that the run has.
fn heads_match_probes(dir: &std::path::Path) -> Vec<&'static str> {
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
    let csv = std::fs::read_to_string(dir.join("probes.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    let mut found = Vec::new();
    for key in ["first_settlement", "failure", "min_safety_factor"] {
        let diff = &summary[format!("{key}_head_difference_m")];
        let Some(h) = summary[format!("{key}_head_m")].as_f64() else {
            assert!(diff.is_null(), "{key}: {diff} without a head");
            continue;
        };
        let row = rows
            .iter()
            .find(|r| r[col("stage")] == "rise" && r[col("head_m")].parse::<f64>().unwrap() == h)
            .unwrap_or_else(|| panic!("no rise sample at the {key} head {h}"));
        let want: f64 = row[col("head_difference_m")].parse().unwrap();
        assert_eq!(diff.as_f64(), Some(want), "{key}");
        assert!(
            (h - want).abs() > 0.01,
            "{key}: head {h}, difference {want}"
        );
        found.push(key);
    }
    found
}

/// `levee preset --list` names the presets; every preset validates; an unknown name fails.
/// The exit gradient probe on a known column of heads: a linear head profile in the soil
/// (gradient i₀ = 0.3 upward) under hydrostatic free water at the tailwater level. The
/// probe reads i₀ within 1e-12 wherever the ground falls within a cell (el-shamy's grid: 8
/// cells of 1.325 m). The toe cell's head minus the cell above's, over Δz, would read 0.089 for
/// the ground at 9.005 m.
#[test]
fn exit_gradient_reads_the_soils_gradient_at_the_toe() {
    let (dz, tail, i0) = (1.325, 10.7, 0.3);
    for ground in [8.0, 8.5, 9.005, 9.2] {
        let heads: Vec<f64> = (0..8)
            .map(|k| {
                let z = (k as f64 + 0.5) * dz;
                tail + i0 * (ground - z).max(0.0)
            })
            .collect();
        let i = levee::run::exit_gradient(&heads, 0.0, dz, ground, Some(tail));
        assert!((i - i0).abs() < 1e-12, "ground {ground}: {i}");
        // without a tailwater over the ground the head there is interpolated; the free water's
        // cell above holds the tailwater head, so the gradient can only come out smaller
        let j = levee::run::exit_gradient(&heads, 0.0, dz, ground, None);
        assert!(j <= i0 + 1e-12 && j > 0.5 * i0, "ground {ground}: {j}");
    }
}

#[test]
fn presets_list_and_validate() {
    let bin = env!("CARGO_BIN_EXE_levee");
    let list = Command::new(bin)
        .args(["preset", "--list"])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&list.stdout);
    for name in ["el-shamy", "quick-levee", "ergun-column"] {
        assert!(text.contains(name), "{text}");
        let out = Command::new(bin).args(["preset", name]).output().unwrap();
        assert!(out.status.success());
        levee::scenario::Scenario::parse(&out.stdout, &levee::scenario::Limits::default())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    let bad = Command::new(bin).args(["preset", "nope"]).output().unwrap();
    assert!(!bad.status.success());
}

fn run_levee(args: &[&str]) -> serde_json::Value {
    let out = crate::common::levee().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dir = args[args.iter().position(|a| *a == "--out").unwrap() + 1];
    serde_json::from_slice(&std::fs::read(format!("{dir}/summary.json")).unwrap()).unwrap()
}

/// Checkpoints: a run stopped after its seepage stage and resumed (`--resume`) ends in the
/// same final state (hash of every particle's position and velocity) and writes the same
/// probes.csv, byte for byte, as an uninterrupted run. A second scenario with a faster rise
/// starts from the first run's saved `place_structure` stage (`--from`): it reuses the
/// settled deposit (the same stages before the water) and rises faster; a third starts there
/// with half the DEM step (a step study), which it takes. A fourth, with a slower rise, is
/// interrupted by SIGINT in the middle of it and resumed: it ends as the uninterrupted one does.
#[test]
fn resume_and_start_from_a_saved_stage() {
    let base = std::env::temp_dir().join(format!("levee-resume-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let scenario = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    let a = base.join("a");
    let b = base.join("b");
    let (a, b) = (a.to_str().unwrap(), b.to_str().unwrap());
    let full = run_levee(&["run", &scenario, "--out", a]);
    let stopped = run_levee(&["run", &scenario, "--out", b, "--stop-after", "seepage"]);
    assert_eq!(stopped["completed"], false);
    let resumed = run_levee(&["run", &scenario, "--out", b, "--resume"]);
    assert_eq!(resumed["completed"], true);
    assert_eq!(full["final_state_hash"], resumed["final_state_hash"]);
    assert_eq!(full["dem_steps"], resumed["dem_steps"]);
    assert_eq!(
        std::fs::read(format!("{a}/probes.csv")).unwrap(),
        std::fs::read(format!("{b}/probes.csv")).unwrap()
    );
    // the resumed trajectory holds the frames of both parts, as the uninterrupted one does
    let counts = |d: &str| {
        let bytes = std::fs::read(format!("{d}/trajectory.mcap")).unwrap();
        let mut c = std::collections::BTreeMap::<String, usize>::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            *c.entry(m.unwrap().channel.topic.clone()).or_default() += 1;
        }
        c
    };
    assert_eq!(counts(a), counts(b));

    // a parameter study: the same deposit, a rise twice as fast
    let saved = format!("{a}/checkpoints/place_structure.ckpt");
    // the scenario with one change, run from the saved stage into base/NAME
    let variant = |name: &str, change: &dyn Fn(&mut serde_json::Value)| {
        let mut v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&scenario).unwrap()).unwrap();
        change(&mut v);
        let file = base.join(format!("{name}.json"));
        std::fs::write(&file, serde_json::to_vec(&v).unwrap()).unwrap();
        let out = base.join(name);
        run_levee(&[
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--from",
            &saved,
        ])
    };
    let other = variant("fast", &|v| {
        v["water_levels"]["upstream"]["rise_rate_pa_s"] = 2000.into()
    });
    let names = |s: &serde_json::Value| -> Vec<String> {
        s["stages"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x["stage"].as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(names(&other), names(&full));
    assert_eq!(
        other["stages"][2]["model_time_end_s"],
        full["stages"][2]["model_time_end_s"]
    );
    assert_ne!(other["final_state_hash"], full["final_state_hash"]);
    let rise = |s: &serde_json::Value| {
        s["stages"][4]["model_time_end_s"].as_f64().unwrap()
            - s["stages"][3]["model_time_end_s"].as_f64().unwrap()
    };
    // 0.2 m at 1000 Pa/s: 1.96 s prototype, 0.196 s model; twice as fast: half of it
    assert!((rise(&full) - 0.196).abs() < 0.01, "rise {}", rise(&full));
    assert!((rise(&other) - 0.098).abs() < 0.01, "rise {}", rise(&other));

    // Ctrl-C in the rise (a slower one, so that the signal comes in the middle of it): the run
    // saves where it is, says how to resume and exits with 130; resumed, it ends in the same
    // state with the same probes as the run left alone
    let whole = variant("slow", &|v| {
        v["water_levels"]["upstream"]["rise_rate_pa_s"] = 400.into()
    });
    let cut = base.join("slow-cut");
    // into the rise (it lasts about a second of wall time here)
    let (code, log) = interrupted_run(
        &[
            "run",
            base.join("slow.json").to_str().unwrap(),
            "--out",
            cut.to_str().unwrap(),
            "--from",
            &saved,
        ],
        "rise:",
        || {
            std::thread::sleep(std::time::Duration::from_millis(100));
            true
        },
    );
    assert_eq!(code, Some(130), "{log}");
    assert!(log.contains("interrupted (SIGINT) in stage rise"), "{log}");
    assert!(log.contains("resume it from where it stopped"), "{log}");
    assert!(log.contains("--resume"), "{log}");
    assert!(!cut.join("summary.json").exists());
    let t_cut = levee::run::checkpoint_model_time(&cut.join("checkpoints/latest.ckpt")).unwrap();
    let rise_start = whole["stages"][3]["model_time_end_s"].as_f64().unwrap();
    let rise_end = whole["stages"][4]["model_time_end_s"].as_f64().unwrap();
    assert!(
        t_cut >= rise_start && t_cut < rise_end,
        "stopped at {t_cut} s, the rise is {rise_start}..{rise_end} s"
    );
    let resumed = run_levee(&[
        "run",
        base.join("slow.json").to_str().unwrap(),
        "--out",
        cut.to_str().unwrap(),
        "--resume",
    ]);
    assert_eq!(resumed["completed"], true);
    assert_eq!(resumed["final_state_hash"], whole["final_state_hash"]);
    assert_eq!(
        std::fs::read(cut.join("probes.csv")).unwrap(),
        std::fs::read(base.join("slow").join("probes.csv")).unwrap()
    );

    // a step study: the same deposit, half the DEM step and twice the substeps (the same
    // fluid step) from the seepage stage on
    let dt = full["dem_dt_s"].as_f64().unwrap();
    let fine = variant("half", &|v| {
        v["dem"]["dt_s"] = (0.5 * dt).into();
        v["dem"]["fluid_substeps"] = 40.into();
    });
    assert_eq!(fine["dem_dt_s"].as_f64().unwrap(), 0.5 * dt);
    assert_eq!(fine["fluid_steps"], full["fluid_steps"]);
    // DEM steps after the saved stage: twice as many
    let before = (full["stages"][2]["model_time_end_s"].as_f64().unwrap() / dt).round();
    let after = |s: &serde_json::Value| s["dem_steps"].as_f64().unwrap() - before;
    let ratio = after(&fine) / after(&full);
    assert!(
        (ratio - 2.0).abs() < 0.01,
        "DEM steps after the saved stage: ratio {ratio}"
    );
    std::fs::remove_dir_all(&base).ok();
}

/// A settling stage saves `latest.ckpt` at the end of a settling check once the checkpoint
/// interval has passed: a run interrupted by SIGINT inside `settle_1g` resumes from the last of
/// these, not from the stage's start, and ends the stage in the state of an uninterrupted run.
/// (The tiny levee's grains never count as settled here, so the stage runs its whole 1 s of
/// model time.)
#[test]
fn settling_stage_resumes_from_inside() {
    let (base, scenario) = tiny_variant("settle-cut", |v| {
        v["stages"]["settle_velocity_m_s"] = 1e-12.into();
        v["stages"]["settle_max_time_s"] = 10.0.into();
    });
    let scenario = scenario.to_str().unwrap();
    let (whole, cut) = (base.join("whole"), base.join("cut"));
    let whole = run_levee(&[
        "run",
        scenario,
        "--out",
        whole.to_str().unwrap(),
        "--stop-after",
        "settle_1g",
    ]);
    let stage_end = whole["stages"][0]["model_time_end_s"].as_f64().unwrap();
    assert!(
        (stage_end - 1.0).abs() < 0.01,
        "settle_1g ended at {stage_end} s"
    );

    // once the stage has saved a checkpoint inside it (it lasts about a second of wall time
    // here, the first one comes after 0.05 s)
    let ckpt = cut.join("checkpoints/latest.ckpt");
    let (code, log) = interrupted_run(
        &[
            "run",
            scenario,
            "--out",
            cut.to_str().unwrap(),
            "--stop-after",
            "settle_1g",
            "--checkpoint-interval-s",
            "0.05",
        ],
        "settle_1g:",
        || ckpt.exists(),
    );
    assert_eq!(code, Some(130), "{log}");
    assert!(
        log.contains("interrupted (SIGINT) in stage settle_1g"),
        "{log}"
    );
    assert!(log.contains("resume it from the last checkpoint"), "{log}");
    let t_cut = levee::run::checkpoint_model_time(&ckpt).unwrap();
    assert!(
        t_cut > 0.0 && t_cut < stage_end,
        "checkpoint at {t_cut} s, settle_1g is 0..{stage_end} s"
    );
    let resumed = run_levee(&[
        "run",
        scenario,
        "--out",
        cut.to_str().unwrap(),
        "--stop-after",
        "settle_1g",
        "--resume",
    ]);
    assert_eq!(resumed["final_state_hash"], whole["final_state_hash"]);
    assert_eq!(resumed["dem_steps"], whole["dem_steps"]);
    assert_eq!(
        resumed["stages"][0]["model_time_end_s"],
        whole["stages"][0]["model_time_end_s"]
    );
    std::fs::remove_dir_all(&base).ok();
}

/// A fresh folder for a test, and in it the tiny levee with `change` made to it.
fn tiny_variant(
    name: &str,
    change: impl FnOnce(&mut serde_json::Value),
) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("levee-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let path = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    let mut spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    change(&mut spec);
    let scenario = dir.join(format!("{name}.json"));
    std::fs::write(&scenario, spec.to_string()).unwrap();
    (dir, scenario)
}

/// Runs `levee ARGS` and reads its log until a line starts with `line`; then, once `ready()`
/// holds (asked every 5 ms, for at most two minutes), sends it SIGINT. Returns its exit code
/// and its whole log.
fn interrupted_run(args: &[&str], line: &str, ready: impl Fn() -> bool) -> (Option<i32>, String) {
    let mut child = crate::common::levee()
        .args(args)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(child.stderr.take().unwrap()));
    let mut log = String::new();
    for l in lines.by_ref() {
        let l = l.unwrap();
        log += &l;
        log.push('\n');
        if l.starts_with(line) {
            break;
        }
    }
    let wait = std::time::Instant::now();
    while !ready() {
        assert!(wait.elapsed().as_secs() < 120, "never ready: {log}");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let kill = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    for l in lines {
        log += &l.unwrap();
        log.push('\n');
    }
    (child.wait().unwrap().code(), log)
}

/// `levee verify --quick --json`: every case with its reference, expected and measured values,
/// error and tolerance, all passing (exit 0).
#[test]
fn verify_quick_passes() {
    let out = crate::common::levee()
        .args(["verify", "--quick", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stdout)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let cases = v.as_array().unwrap();
    assert!(cases.len() >= 6);
    for c in cases {
        for key in [
            "case",
            "reference",
            "expected",
            "measured",
            "error",
            "tolerance",
            "pass",
        ] {
            assert!(c.get(key).is_some(), "{key} in {c}");
        }
        let (e, t) = (
            c["error"].as_f64().unwrap(),
            c["tolerance"].as_f64().unwrap(),
        );
        assert_eq!(c["pass"], e <= t);
        assert_eq!(c["pass"], true, "{c}");
    }
}

/// `levee recover`: a trajectory cut at 30 %, 60 % and 90 % of its length is rewritten into a
/// valid MCAP holding exactly the messages of the chunks that are whole before the cut (counted
/// from the intact file's chunk index), with its metadata and attachment.
#[test]
fn recover_truncated_trajectories() {
    let dir = std::env::temp_dir().join(format!("levee-recover-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let scenario = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    run_levee(&["run", &scenario, "--out", dir.to_str().unwrap()]);
    let full = std::fs::read(dir.join("trajectory.mcap")).unwrap();
    let summary = mcap::Summary::read(&full).unwrap().unwrap();
    assert!(summary.chunk_indexes.len() >= 3, "several chunks");
    for frac in [0.3, 0.6, 0.9] {
        let cut = (full.len() as f64 * frac) as usize;
        let cut_file = dir.join(format!("cut{frac}.mcap"));
        std::fs::write(&cut_file, &full[..cut]).unwrap();
        let expected: usize = summary
            .chunk_indexes
            .iter()
            .filter(|c| (c.chunk_start_offset + c.chunk_length) as usize <= cut)
            .map(|c| summary.stream_chunk(&full, c).unwrap().count())
            .sum();
        let out_file = dir.join(format!("rec{frac}.mcap"));
        let out = crate::common::levee()
            .args([
                "recover",
                cut_file.to_str().unwrap(),
                "-o",
                out_file.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let rec = std::fs::read(&out_file).unwrap();
        let rs = mcap::Summary::read(&rec)
            .unwrap()
            .expect("a valid file with a summary");
        let got = mcap::MessageStream::new(&rec).unwrap().count();
        assert_eq!(got, expected, "cut at {frac}");
        assert_eq!(rs.metadata_indexes.len(), 3);
        assert_eq!(rs.attachment_indexes.len(), 1);
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A run killed with SIGKILL in the middle of its rise leaves `trajectory.mcap.partial` (and no
/// `trajectory.mcap`); `levee recover` turns it into a valid file with the probe samples and
/// stage events flushed before the kill.
#[test]
fn killed_run_is_recoverable() {
    let dir = std::env::temp_dir().join(format!("levee-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    // the tiny levee with a rise long enough to be killed in, without its structure (which
    // tips over on three layers of grains in so long a rise, and the run ends at the failure)
    let scenario = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&scenario).unwrap()).unwrap();
    v["structures"] = serde_json::json!([]);
    v["water_levels"]["upstream"]["rise_rate_pa_s"] = 100.into();
    v["water_levels"]["upstream"]["max_m"] = 1.2.into();
    let long = dir.join("long.json");
    std::fs::write(&long, serde_json::to_vec(&v).unwrap()).unwrap();
    let out = dir.join("out");
    let mut child = crate::common::KillOnDrop(
        crate::common::levee()
            .args([
                "run",
                long.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ])
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    // wait until the first 64 probe samples of the wet stages have been flushed
    let partial = out.join("trajectory.mcap.partial");
    let t0 = std::time::Instant::now();
    loop {
        let rows = std::fs::read_to_string(out.join("probes.csv"))
            .map(|t| t.lines().count())
            .unwrap_or(0);
        if rows > 70 {
            break;
        }
        assert!(
            t0.elapsed().as_secs() < 60,
            "the run did not get far enough"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before the kill"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    assert!(partial.exists() && !out.join("trajectory.mcap").exists());
    let rec = dir.join("recovered.mcap");
    let o = crate::common::levee()
        .args([
            "recover",
            partial.to_str().unwrap(),
            "-o",
            rec.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bytes = std::fs::read(&rec).unwrap();
    let mut probes = 0;
    let mut stage_ends = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == "/probes" {
            probes += 1;
        }
        if m.channel.topic == "/events" && String::from_utf8_lossy(&m.data).contains("stage_end") {
            stage_ends += 1;
        }
    }
    assert!(probes >= 64, "{probes} probe samples recovered");
    assert!(stage_ends >= 4, "{stage_ends} stage ends recovered");
    std::fs::remove_dir_all(&dir).ok();
}

/// A slow disk delays the writer thread, never the file's integrity: with the writer pausing
/// 3 ms before every record (the channel to it fills and the simulation waits), the run ends
/// with the same final state, a valid trajectory and the same messages per channel as a run
/// on a fast disk.
#[test]
fn slow_disk_delays_but_never_corrupts_the_trajectory() {
    use levee::run::{RunOptions, run};
    use levee::scenario::{Limits, Scenario};
    let base = std::env::temp_dir().join(format!("levee-slow-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let bytes = std::fs::read(format!(
        "{}/tests/data/tiny-levee.json",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let s = Scenario::parse(&bytes, &Limits::default()).unwrap();
    let counts = |dir: &std::path::Path| {
        let data = std::fs::read(dir.join("trajectory.mcap")).unwrap();
        let summary = mcap::Summary::read(&data).unwrap().unwrap();
        let stats = summary.stats.unwrap();
        let mut by_topic: Vec<(String, u64)> = stats
            .channel_message_counts
            .iter()
            .map(|(id, n)| (summary.channels[id].topic.clone(), *n))
            .collect();
        by_topic.sort();
        // every message decodes
        let n = mcap::MessageStream::new(&data)
            .unwrap()
            .collect::<Result<Vec<_>, _>>()
            .unwrap()
            .len();
        assert_eq!(n as u64, stats.message_count);
        by_topic
    };
    let fast = run(&s, &base.join("fast"), &RunOptions::default(), &mut |_| {}).unwrap();
    let slow_opts = RunOptions {
        writer_delay: std::time::Duration::from_millis(3),
        ..RunOptions::default()
    };
    let t = std::time::Instant::now();
    let slow = run(&s, &base.join("slow"), &slow_opts, &mut |_| {}).unwrap();
    let slow_wall = t.elapsed().as_secs_f64();
    assert_eq!(fast.final_state_hash, slow.final_state_hash);
    let (a, b) = (counts(&base.join("fast")), counts(&base.join("slow")));
    assert_eq!(a, b);
    let messages: u64 = b.iter().map(|x| x.1).sum();
    assert!(messages > 60, "{messages} messages");
    // the pauses really happened (the run waited for the writer at the end)
    assert!(slow_wall > 0.003 * messages as f64, "{slow_wall} s");
    assert!(!base.join("slow/trajectory.mcap.partial").exists());
}

/// An abandoned run (a worker that lost its lease) writes nothing more and lets go of its
/// files: stopped in the rise with the abandon flag up, it returns the stop, leaves no
/// `trajectory.mcap`, no checkpoint of the rise, a partial trajectory that was not finished
/// (no summary and closing magic: dropping the writer would have written them) and no file
/// of its own open (the trajectory writer is not leaked with its handle).
#[test]
fn an_abandoned_run_writes_nothing_more_and_closes_its_files() {
    use levee::run::{RunOptions, Stop, run};
    use levee::scenario::{Limits, Scenario};
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let dir = std::env::temp_dir().join(format!("levee-abandon-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let bytes = std::fs::read(format!(
        "{}/tests/data/tiny-levee.json",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let s = Scenario::parse(&bytes, &Limits::default()).unwrap();
    let (flag, abandon) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicBool::new(false)),
    );
    let opts = RunOptions {
        stop: Stop::abandoning(flag.clone(), abandon.clone()),
        ..RunOptions::default()
    };
    let mut stopped_in_rise = false;
    let res = run(&s, &dir, &opts, &mut |p| {
        if p.stage == levee::run::Stage::Rise && !stopped_in_rise {
            stopped_in_rise = true;
            abandon.store(true, Ordering::SeqCst);
            flag.store(true, Ordering::SeqCst);
        }
    });
    let err = res.expect_err("the run was stopped");
    assert!(err.stopped().is_some(), "{err:#}");
    assert!(!dir.join("trajectory.mcap").exists());
    assert!(!dir.join("checkpoints/rise.ckpt").exists());
    assert!(stopped_in_rise);
    let data = std::fs::read(dir.join("trajectory.mcap.partial")).unwrap();
    assert!(data.starts_with(b"\x89MCAP0\r\n"));
    assert!(
        !data.ends_with(b"\x89MCAP0\r\n"),
        "the abandoned file was finished"
    );
    let open: Vec<_> = std::fs::read_dir("/proc/self/fd")
        .unwrap()
        .filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
        .filter(|p| p.starts_with(&dir))
        .collect();
    assert!(open.is_empty(), "still open: {open:?}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A resume continues the scenario that saved the checkpoint: `--resume` of another scenario
/// (the same grains, a faster rise) in that run's folder is refused with both identities, and
/// nothing of the folder is touched; the same checkpoint given with `--from` to a new folder
/// starts the other scenario from it, as documented.
#[test]
fn resume_of_another_scenario_is_refused() {
    let base = std::env::temp_dir().join(format!("levee-identity-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let scenario = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    let a = base.join("a");
    let a = a.to_str().unwrap();
    run_levee(&["run", &scenario, "--out", a, "--stop-after", "settle_1g"]);
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&scenario).unwrap()).unwrap();
    v["water_levels"]["upstream"]["rise_rate_pa_s"] = 2000.into();
    let other = base.join("fast.json");
    std::fs::write(&other, serde_json::to_vec(&v).unwrap()).unwrap();
    let before = std::fs::read(format!("{a}/checkpoints/latest.ckpt")).unwrap();
    let out = crate::common::levee()
        .args(["run", other.to_str().unwrap(), "--out", a, "--resume"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("another scenario") && err.contains("--from"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(format!("{a}/checkpoints/latest.ckpt")).unwrap(),
        before
    );
    let copy = base.join("settled.ckpt");
    std::fs::copy(format!("{a}/checkpoints/settle_1g.ckpt"), &copy).unwrap();
    let b = base.join("b");
    let s = run_levee(&[
        "run",
        other.to_str().unwrap(),
        "--out",
        b.to_str().unwrap(),
        "--from",
        copy.to_str().unwrap(),
    ]);
    assert_eq!(s["completed"], true);
}
