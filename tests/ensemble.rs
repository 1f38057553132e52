//! Ensembles and fragility curves: the statistics against hand-computed cases and closed
//! forms, the ensemble document's validation, the draws, and a small ensemble end to end
//! (members sharing deposits, a second run that finds them done, the aggregate's counts).

use std::path::PathBuf;
use std::time::Duration;

use levee::run::ensemble::{EnsembleOptions, MemberEnd, run_ensemble};
use levee::scenario::Limits;
use levee::scenario::ensemble::{Ensemble, EnsembleLimits};
use levee::tools::fragility::{
    self, MemberResult, Outcome, empirical, fit_lognormal, log_likelihood, wilson, z_of,
};

fn tiny() -> serde_json::Value {
    let path = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn parse(v: &serde_json::Value) -> Result<Ensemble, levee::scenario::Invalid> {
    Ensemble::parse(
        v.to_string().as_bytes(),
        &Limits::default(),
        &EnsembleLimits::default(),
    )
}

fn fresh(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("levee-ensemble-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Wilson's interval for 3 of 10 and 0 of 10 at 95 % (the tabulated 0.1078–0.6032 and
/// 0–0.2775), and z = 1.959964.
#[test]
fn wilson_interval_matches_its_tabulated_values() {
    let z = z_of(0.95);
    assert!((z - 1.959_964).abs() < 1e-6, "{z}");
    let (a, b) = wilson(3, 10, z);
    assert!(
        (a - 0.1078).abs() < 1e-4 && (b - 0.6032).abs() < 1e-4,
        "{a} {b}"
    );
    let (a, b) = wilson(0, 10, z);
    assert!(a == 0.0 && (b - 0.2775).abs() < 1e-4, "{a} {b}");
    let (a, b) = wilson(10, 10, z);
    assert!((a - 0.7225).abs() < 1e-4 && b == 1.0, "{a} {b}");
}

/// The empirical curve of a fixed set: failures at 1, 2, 2 and 3 m, two members that reached
/// 4 m and one that stopped at 1.5 m without failing (left out above 1.5 m).
#[test]
fn empirical_curve_counts_known_members_at_each_head() {
    let f = |e: f64| Outcome {
        event_m: Some(e),
        reached_m: e,
    };
    let c = |r: f64| Outcome {
        event_m: None,
        reached_m: r,
    };
    let set = [f(1.0), f(2.0), f(2.0), f(3.0), c(4.0), c(4.0), c(1.5)];
    let curve = empirical(&set, &[0.5, 1.0, 2.0, 3.5, 4.5], z_of(0.95));
    let got: Vec<(usize, usize)> = curve.iter().map(|p| (p.events, p.members)).collect();
    assert_eq!(got, [(0, 7), (1, 7), (3, 6), (4, 6), (4, 4)]);
    assert_eq!(curve[2].probability, Some(0.5));
    assert_eq!(curve[4].probability, Some(1.0));
    let (a, b) = wilson(3, 6, z_of(0.95));
    assert_eq!((curve[2].lower, curve[2].upper), (Some(a), Some(b)));
}

/// Without censoring the log-normal's maximum likelihood has a closed form: ln θ the mean of
/// ln H, β the root mean square of its deviations, and Wald intervals from the information
/// n/β² and 2n: θ·exp(±z β/√n) and β·exp(±z/√(2n)).
#[test]
fn lognormal_fit_without_censoring_is_the_closed_form() {
    let heads = [2.1, 2.4, 2.45, 2.9, 3.3, 1.8, 2.7, 3.05];
    let set: Vec<Outcome> = heads
        .iter()
        .map(|&h| Outcome {
            event_m: Some(h),
            reached_m: h,
        })
        .collect();
    let z = z_of(0.95);
    let fit = fit_lognormal(&set, z).unwrap();
    let n = heads.len() as f64;
    let mu = heads.iter().map(|h: &f64| h.ln()).sum::<f64>() / n;
    let beta = (heads.iter().map(|h| (h.ln() - mu).powi(2)).sum::<f64>() / n).sqrt();
    let rel = |a: f64, b: f64| ((a - b) / b).abs();
    assert!(rel(fit.median_m, mu.exp()) < 1e-9, "{fit:?}");
    assert!(rel(fit.beta, beta) < 1e-9, "{fit:?}");
    let m_ci = [
        (mu - z * beta / n.sqrt()).exp(),
        (mu + z * beta / n.sqrt()).exp(),
    ];
    let b_ci = [
        beta * (-z / (2.0 * n).sqrt()).exp(),
        beta * (z / (2.0 * n).sqrt()).exp(),
    ];
    for k in 0..2 {
        assert!(rel(fit.median_interval_m[k], m_ci[k]) < 1e-7, "{fit:?}");
        assert!(rel(fit.beta_interval[k], b_ci[k]) < 1e-7, "{fit:?}");
    }
    assert_eq!((fit.events, fit.censored), (8, 0));
    assert!((fit.probability(fit.median_m) - 0.5).abs() < 1e-12);
}

/// With censoring there is no closed form: the fit must be the maximum of the likelihood,
/// found here independently by a grid search over (ln θ, β) with the survival written from
/// erfc; the fit's parameters agree to the grid's resolution and its likelihood is no lower.
#[test]
fn lognormal_fit_with_censoring_maximises_the_likelihood() {
    let mut set: Vec<Outcome> = [1.6, 2.2, 2.5, 2.6, 3.1, 3.4]
        .iter()
        .map(|&h| Outcome {
            event_m: Some(h),
            reached_m: h,
        })
        .collect();
    for r in [3.5, 3.5, 3.5, 2.0] {
        set.push(Outcome {
            event_m: None,
            reached_m: r,
        });
    }
    let fit = fit_lognormal(&set, z_of(0.95)).unwrap();
    assert_eq!((fit.events, fit.censored), (6, 4));
    let ll = |mu: f64, beta: f64| -> f64 {
        set.iter()
            .map(|o| match o.event_m {
                Some(e) => {
                    let z = (e.ln() - mu) / beta;
                    -0.5 * z * z - beta.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
                }
                None => {
                    let z = (o.reached_m.ln() - mu) / beta;
                    (0.5 * statrs::function::erf::erfc(z / std::f64::consts::SQRT_2)).ln()
                }
            })
            .sum()
    };
    let (mut best, mut at) = (f64::NEG_INFINITY, (0.0, 0.0));
    for i in 0..=600 {
        let mu = 0.6 + 0.9 * i as f64 / 600.0;
        for j in 1..=600 {
            let beta = 0.8 * j as f64 / 600.0;
            let l = ll(mu, beta);
            if l > best {
                best = l;
                at = (mu, beta);
            }
        }
    }
    assert!(
        (fit.median_m.ln() - at.0).abs() < 2e-3 && (fit.beta - at.1).abs() < 2e-3,
        "fit {fit:?}, grid maximum at {at:?}"
    );
    assert!(
        fit.log_likelihood >= best - 1e-9,
        "{} < {best}",
        fit.log_likelihood
    );
    assert!((fit.log_likelihood - ll(fit.median_m.ln(), fit.beta)).abs() < 1e-9);
    assert!((log_likelihood(&set, fit.median_m.ln(), fit.beta) - fit.log_likelihood).abs() < 1e-12);
    // censoring pulls the median above the failures' own
    let uncensored: Vec<Outcome> = set
        .iter()
        .copied()
        .filter(|o| o.event_m.is_some())
        .collect();
    assert!(fit.median_m > fit_lognormal(&uncensored, 1.96).unwrap().median_m);
}

/// Too few failures, or all at one head, give no fit and say why.
#[test]
fn lognormal_fit_is_refused_without_two_distinct_failures() {
    let one = [
        Outcome {
            event_m: Some(2.0),
            reached_m: 2.0,
        },
        Outcome {
            event_m: None,
            reached_m: 4.0,
        },
    ];
    assert!(
        fit_lognormal(&one, 1.96)
            .unwrap_err()
            .contains("at least two")
    );
    let same = [one[0], one[0], one[1]];
    assert!(fit_lognormal(&same, 1.96).unwrap_err().contains("same H"));
}

/// Quantiles (type 7) and the grid of heads.
#[test]
fn quantiles_and_grid() {
    let v = [1.0, 2.0, 3.0, 4.0];
    assert!((fragility::quantile(&v, 0.1) - 1.3).abs() < 1e-12);
    assert_eq!(fragility::quantile(&v, 0.5), 2.5);
    let g = fragility::grid(0.23);
    assert!((g[1] - 0.005).abs() < 1e-15, "{g:?}");
    assert!(*g.last().unwrap() == 0.23 && g.len() == 47, "{g:?}");
    assert_eq!(fragility::grid(6.0)[1], 0.2);
    // the top where it falls between two steps
    let g = fragility::grid(5.55);
    assert_eq!(g.len(), 29, "{g:?}");
    assert!((g[27] - 5.4).abs() < 1e-12 && g[28] == 5.55, "{g:?}");
    assert!(fragility::grid(0.0).is_empty());
}

/// A bad document gets every problem at once: the scenario's, the ensemble's schema and
/// rules, each with its pointer.
#[test]
fn bad_ensemble_documents_name_every_field() {
    let mut v = tiny();
    v["domain"]["length_m"] = (-1.0).into();
    v["ensemble"] = serde_json::json!({
        "members": 0,
        "perturb": [
            {"field": "/soil/contact/friction", "distribution": "gamma"},
            {"field": "/structures/0/density_kg_m3", "distribution": "lognormal", "mean": 3.0}
        ],
        "color": "red"
    });
    let problems = parse(&v).unwrap_err().0;
    let pointers: Vec<&str> = problems.iter().map(|p| p.pointer.as_str()).collect();
    for want in [
        "/domain/length_m",
        "/ensemble",
        "/ensemble/members",
        "/ensemble/perturb/0/distribution",
        "/ensemble/perturb/1",
    ] {
        assert!(pointers.contains(&want), "{want} missing in {problems:#?}");
    }

    let mut v = tiny();
    v["ensemble"] = serde_json::json!({
        "members": 3,
        "seeds": [1, 2],
        "perturb": [
            {"field": "/soil/no_such_field", "distribution": "uniform", "min": 0, "max": 1},
            {"field": "/fluid_grid/cells/0", "distribution": "uniform", "min": 4, "max": 8},
            {"field": "/seed", "distribution": "uniform", "min": 4, "max": 8},
            {"field": "/soil/contact/friction", "distribution": "normal", "mean": 0.5, "sd": 0.01,
             "min": 0.9},
            {"field": "/soil/contact/friction", "distribution": "uniform", "min": 0.3, "max": 0.2}
        ]
    });
    let problems = parse(&v).unwrap_err().0;
    let has = |pointer: &str, text: &str| {
        problems
            .iter()
            .any(|p| p.pointer == pointer && p.reason.contains(text))
    };
    assert!(
        has("/ensemble/seeds", "2 seeds for 3 members"),
        "{problems:#?}"
    );
    assert!(
        has("/ensemble/perturb/0/field", "no field"),
        "{problems:#?}"
    );
    assert!(
        has("/ensemble/perturb/1/field", "whole number"),
        "{problems:#?}"
    );
    assert!(
        has("/ensemble/perturb/2/field", "/ensemble/seeds"),
        "{problems:#?}"
    );
    assert!(
        has("/ensemble/perturb/3/min", "bounds hold"),
        "{problems:#?}"
    );
    assert!(has("/ensemble/perturb/4/field", "already"), "{problems:#?}");
    assert!(has("/ensemble/perturb/4/max", "not above"), "{problems:#?}");

    // a draw that makes a member's scenario invalid is pointed at its perturbation
    let mut v = tiny();
    v["ensemble"] = serde_json::json!({
        "members": 2,
        "perturb": [{"field": "/soil/contact/friction", "distribution": "uniform",
                     "min": -1.0, "max": -0.5}]
    });
    let problems = parse(&v).unwrap_err().0;
    assert_eq!(problems.len(), 2, "{problems:#?}");
    for (k, p) in problems.iter().enumerate() {
        assert_eq!(p.pointer, "/ensemble/perturb/0");
        assert!(
            p.reason.starts_with(&format!("member {k} (seed {}", k + 1)),
            "{p:?}"
        );
        assert!(p.reason.contains("/soil/contact/friction"), "{p:?}");
    }

    // too many members for the limit
    let mut v = tiny();
    v["ensemble"] = serde_json::json!({"members": 11});
    let lim = EnsembleLimits { max_members: 10 };
    let err = Ensemble::parse(v.to_string().as_bytes(), &Limits::default(), &lim).unwrap_err();
    assert_eq!(err.0[0].pointer, "/ensemble/members");
    assert!(err.0[0].reason.contains("at most 10"), "{err}");
}

/// Members get their seeds and draws; a field the document leaves at its default can be
/// drawn; adding members leaves the earlier members' draws as they were.
#[test]
fn members_carry_their_seeds_and_draws() {
    let mut v = tiny();
    v["ensemble"] = serde_json::json!({
        "members": 3,
        "sampling_seed": 11,
        "perturb": [
            {"field": "/soil/contact/friction", "distribution": "normal", "mean": 0.5,
             "sd": 0.05, "min": 0.35, "max": 0.65},
            {"field": "/water_levels/upstream/rise_rate_pa_s", "distribution": "uniform",
             "min": 800, "max": 1200}
        ]
    });
    let e = parse(&v).unwrap();
    assert_eq!(e.members.len(), 3);
    for (k, m) in e.members.iter().enumerate() {
        assert_eq!(m.seed, 1 + k as u64);
        assert_eq!(m.scenario.spec.seed, m.seed);
        let f = m.drawn[0].value;
        assert!((0.35..=0.65).contains(&f), "{f}");
        assert_eq!(m.scenario.spec.soil.contact.friction, f);
        let r = m.drawn[1].value;
        assert!((800.0..1200.0).contains(&r), "{r}");
        assert_eq!(
            m.scenario.spec.water_levels["upstream"].rise_rate_pa_s, r,
            "member {k}"
        );
    }
    assert_ne!(e.members[0].drawn[0].value, e.members[1].drawn[0].value);
    v["ensemble"]["members"] = 5.into();
    let more = parse(&v).unwrap();
    for k in 0..3 {
        assert_eq!(more.members[k].drawn, e.members[k].drawn);
    }
}

/// Four tiny members, two seeds, each seed twice with its own rise rate: two prepare their
/// deposit and two start from it; every member finishes, the aggregate counts them and
/// carries each member's heads from its summary; a second run finds every member done.
#[test]
fn a_small_ensemble_runs_end_to_end_sharing_deposits() {
    let dir = fresh("e2e");
    let mut v = tiny();
    v["failure"]["failure_tilt_deg"] = 0.5.into();
    v["ensemble"] = serde_json::json!({
        "members": 4,
        "seeds": [1, 1, 2, 2],
        "perturb": [{"field": "/water_levels/upstream/rise_rate_pa_s",
                     "distribution": "uniform", "min": 800, "max": 1200}]
    });
    let e = parse(&v).unwrap();
    let opts = EnsembleOptions {
        parallel: 2,
        threads: 1,
        deposits: Some(levee::run::Deposits {
            dir: dir.join("deposits"),
            reuse: true,
        }),
        ..Default::default()
    };
    // every member's progress: each stage it runs, in order (a stage twice where it ran over
    // a minute)
    let stages = std::sync::Mutex::new(vec![Vec::new(); 4]);
    let note = |n: levee::run::ensemble::Note<'_>| {
        if let levee::run::ensemble::Note::Progress(m, p) = n {
            stages.lock().unwrap()[m.index].push(p.stage);
        }
    };
    let ends = run_ensemble(&e, &dir.join("out"), &opts, &note).unwrap();
    let reused: Vec<bool> = ends
        .iter()
        .map(|end| match end {
            Some(MemberEnd::Finished(s)) => s.deposit.as_ref().unwrap().reused,
            other => panic!("{other:?}"),
        })
        .collect();
    assert_eq!(reused.iter().filter(|r| **r).count(), 2, "{reused:?}");
    // each seed's pair holds one preparation and one reuse
    assert!(
        reused[0] != reused[1] && reused[2] != reused[3],
        "{reused:?}"
    );
    // a member that prepared went through every stage, one from a stored deposit through the
    // wet ones
    use levee::run::Stage;
    for (k, mut seen) in stages.into_inner().unwrap().into_iter().enumerate() {
        assert!(
            seen.windows(2).all(|w| w[0] <= w[1]),
            "member {k}: {seen:?}"
        );
        seen.dedup();
        let want = if reused[k] {
            vec![Stage::Seepage, Stage::Rise]
        } else {
            Stage::ALL.to_vec()
        };
        assert_eq!(seen, want, "member {k}");
    }

    let f = fragility::aggregate(&dir.join("out")).unwrap();
    assert_eq!((f.members_total, f.members_finished), (4, 4));
    assert_eq!((f.members_failed, f.members_missing), (0, 0));
    assert_eq!(f.deposits_reused, 2);
    for (m, end) in f.members.iter().zip(&ends) {
        let Some(MemberEnd::Finished(s)) = end else {
            unreachable!()
        };
        assert_eq!(m.failure_head_difference_m, s.failure_head_difference_m);
        assert_eq!(
            m.first_settlement_head_difference_m,
            s.first_settlement_head_difference_m
        );
        assert_eq!(m.failed, Some(s.failure_head_difference_m.is_some()));
    }
    let failed = f.members.iter().filter(|m| m.failed == Some(true)).count();
    let last = f.failure.points.last().unwrap();
    assert_eq!(last.events, failed, "{last:?}");
    fragility::write(&dir.join("out"), &f).unwrap();
    // the PI-XML beside it is what `levee export` of the ensemble's folder writes
    let xml = std::fs::read_to_string(dir.join("out/fragility.xml")).unwrap();
    let exported = levee::tools::export::export_dir(
        &dir.join("out"),
        levee::tools::export::Format::PiXml,
        jiff::Timestamp::UNIX_EPOCH,
    )
    .unwrap();
    assert_eq!(xml, exported);
    let timed = f.rise_time_s.iter().filter(|t| t.is_some()).count();
    let events = pi_events(&xml, "structure", "failure_probability").len();
    assert!(events >= 2 && events <= timed, "{events} of {timed}");
    let csv = std::fs::read_to_string(dir.join("out/fragility.csv")).unwrap();
    assert_eq!(csv.lines().count(), f.failure.points.len() + 1);
    assert!(csv.starts_with("head_difference_m,upstream_level_m,members,failures,p_failure"));
    // the reliability index column is Φ⁻¹(1 − P) of the fitted failure probability
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |n: &str| head.iter().position(|h| *h == n).unwrap();
    let (ip, ib) = (
        col("p_failure_lognormal"),
        col("reliability_index_lognormal"),
    );
    let normal = statrs::distribution::Normal::new(0.0, 1.0).unwrap();
    let mut checked = 0;
    for l in lines {
        let cells: Vec<&str> = l.split(',').collect();
        if let (Ok(p), Ok(b)) = (cells[ip].parse::<f64>(), cells[ib].parse::<f64>()) {
            use statrs::distribution::ContinuousCDF;
            assert!((normal.cdf(-b) - p).abs() < 3e-6, "{l}");
            checked += 1;
        }
    }
    assert_eq!(
        checked > 0,
        f.failure.lognormal.is_some(),
        "{:?}",
        f.failure.lognormal_problem
    );

    let again = run_ensemble(&e, &dir.join("out"), &opts, &|_| {}).unwrap();
    assert!(
        again.iter().all(|end| matches!(end, Some(MemberEnd::Done))),
        "{again:?}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The aggregate counts a member whose run failed (its error.txt) and one not run, and
/// makes the curves of the finished ones.
#[test]
fn the_aggregate_reports_failed_and_missing_members() {
    let results = vec![
        member(0, "finished", Some(2.0), 3.0),
        member(1, "failed", None, 0.0),
        member(2, "missing", None, 0.0),
        member(3, "finished", None, 3.0),
    ];
    let f = fragility::from_results("t", results, &[vec![], vec![], vec![], vec![]]);
    assert_eq!(
        (f.members_finished, f.members_failed, f.members_missing),
        (2, 1, 1)
    );
    let at_3 = f
        .failure
        .points
        .iter()
        .find(|p| p.head_difference_m >= 3.0)
        .unwrap();
    assert_eq!((at_3.events, at_3.members), (1, 2));
    assert!(f.failure.lognormal.is_none());
    assert!(
        f.failure
            .lognormal_problem
            .as_deref()
            .unwrap()
            .contains("at least two")
    );
}

fn member(index: usize, status: &str, failure: Option<f64>, reached: f64) -> MemberResult {
    MemberResult {
        index,
        seed: index as u64,
        drawn: vec![],
        status: status.into(),
        error: None,
        first_settlement_head_difference_m: None,
        failure_head_difference_m: failure,
        failed: Some(failure.is_some()),
        max_head_difference_m: Some(reached),
        deposit_reused: None,
        wall_time_s: None,
    }
}

/// `levee ensemble` with a bad document exits 2, lists the problems and writes nothing.
#[test]
fn the_ensemble_command_refuses_a_bad_document_and_writes_nothing() {
    let dir = fresh("cli");
    let mut v = tiny();
    v["ensemble"] = serde_json::json!({"members": 0});
    let doc = dir.join("bad.json");
    std::fs::write(&doc, v.to_string()).unwrap();
    let out = crate::common::levee()
        .args(["ensemble", doc.to_str().unwrap(), "--out"])
        .arg(dir.join("out"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/ensemble/members"), "{err}");
    assert!(!dir.join("out").exists());
    std::fs::remove_dir_all(&dir).ok();
}

/// `levee ensemble --aggregate-only` runs no member: of three, the one a one-member ensemble of
/// the same document ran before counts as finished and the two others as not run (no folder of
/// theirs gets a summary); a member folder whose scenario is not the document's is refused by
/// its name, and nothing is written over.
#[test]
fn the_ensemble_command_can_aggregate_only_what_finished() {
    let dir = fresh("aggregate-only");
    let out = dir.join("out");
    let ensemble = |members: usize, extra: &[&str]| {
        let mut v = tiny();
        v["ensemble"] = serde_json::json!({ "members": members });
        let doc = dir.join(format!("e{members}.json"));
        std::fs::write(&doc, v.to_string()).unwrap();
        crate::common::levee()
            .args(["ensemble", doc.to_str().unwrap(), "--deposits", "off"])
            .args(["--threads", "1", "--out"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    let one = ensemble(1, &[]);
    assert!(
        one.status.success(),
        "{}",
        String::from_utf8_lossy(&one.stderr)
    );
    let three = ensemble(3, &["--aggregate-only"]);
    let said = String::from_utf8_lossy(&three.stdout);
    assert!(
        three.status.success(),
        "{}",
        String::from_utf8_lossy(&three.stderr)
    );
    assert!(said.contains("1 of 3 member(s) finished"), "{said}");
    let f: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("fragility.json")).unwrap())
            .unwrap();
    assert_eq!(f["members_total"], 3);
    assert_eq!(f["members_finished"], 1);
    assert_eq!(f["members_missing"], 2);
    for folder in ["m0001-s2", "m0002-s3"] {
        assert!(
            !out.join("members")
                .join(folder)
                .join("summary.json")
                .exists()
        );
    }
    // the finished member's scenario edited: refused by name, the fragility left as it was
    let before = std::fs::read(out.join("fragility.json")).unwrap();
    let scenario = out.join("members/m0000-s1/scenario.json");
    let mut doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&scenario).unwrap()).unwrap();
    doc["water_levels"]["upstream"]["rise_rate_pa_s"] = 1234.0.into();
    std::fs::write(&scenario, serde_json::to_vec_pretty(&doc).unwrap()).unwrap();
    let stale = ensemble(3, &["--aggregate-only"]);
    let err = String::from_utf8_lossy(&stale.stderr);
    assert_eq!(stale.status.code(), Some(1), "{err}");
    assert!(err.contains("m0000-s1"), "{err}");
    assert_eq!(std::fs::read(out.join("fragility.json")).unwrap(), before);
    std::fs::remove_dir_all(&dir).ok();
}

/// `levee ensemble` runs each member on the backend its scenario asks for: with no Vulkan
/// driver a member that asks for the GPU fails with the adapter's reason (its `error.txt`),
/// never on the CPU.
#[test]
fn an_ensemble_member_that_asks_for_the_gpu_runs_on_it_or_fails() {
    let dir = fresh("gpu-ask");
    let mut v = tiny();
    v["dem"]["backend"] = "gpu".into();
    v["ensemble"] = serde_json::json!({"members": 1});
    let doc = dir.join("asks-gpu.json");
    std::fs::write(&doc, v.to_string()).unwrap();
    let out = crate::common::levee()
        .args(["ensemble", doc.to_str().unwrap(), "--out"])
        .arg(dir.join("out"))
        .env("VK_DRIVER_FILES", "/nonexistent/icd.json")
        .env("VK_ICD_FILENAMES", "/nonexistent/icd.json")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let member = dir.join("out").join("members").join("m0000-s1");
    let why = std::fs::read_to_string(member.join("error.txt")).unwrap_or_default();
    assert!(why.contains("no usable GPU adapter"), "{why} / {err}");
    assert!(
        !member.join("summary.json").exists(),
        "nothing ran on the CPU"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// The tiny levee as an ensemble of `members`, each failing at a tilt of 0.5°, with its rise
/// rate drawn.
fn tiny_ensemble(members: usize) -> serde_json::Value {
    let mut v = tiny();
    v["failure"]["failure_tilt_deg"] = 0.5.into();
    v["ensemble"] = serde_json::json!({
        "members": members,
        "perturb": [{"field": "/water_levels/upstream/rise_rate_pa_s",
                     "distribution": "uniform", "min": 800, "max": 1200}]
    });
    v
}

async fn submit_ensemble(
    c: &reqwest::Client,
    base: &str,
    doc: &serde_json::Value,
) -> (u16, serde_json::Value) {
    let r = c
        .post(format!("{base}/processes/levee-fragility/execution"))
        .json(&serde_json::json!({ "inputs": { "ensemble": doc } }))
        .send()
        .await
        .unwrap();
    let code = r.status().as_u16();
    (code, r.json().await.unwrap())
}

/// Checks a finished ensemble's results: every member finished once, the fragility counts
/// them, the member links and the CSV answer.
/// The job list holds the parent `id` and its `members`; with `members=false` only the
/// parent, and its links keep the filter; any other value of `members` is refused by name.
async fn check_job_list(c: &reqwest::Client, base: &str, id: &str, members: usize) {
    use crate::service::get;
    let (code, all) = get(c, &format!("{base}/jobs?limit=100")).await;
    assert_eq!(code, 200, "{all}");
    assert_eq!(all["jobs"].as_array().unwrap().len(), members + 1, "{all}");
    assert_eq!(all["numberMatched"], members + 1, "{all}");
    let (code, top) = get(c, &format!("{base}/jobs?limit=100&members=false")).await;
    assert_eq!(code, 200, "{top}");
    let jobs = top["jobs"].as_array().unwrap();
    assert_eq!(jobs.len(), 1, "{top}");
    assert_eq!(jobs[0]["jobID"], id, "{top}");
    assert_eq!(jobs[0]["processID"], "levee-fragility", "{top}");
    assert_eq!(top["numberMatched"], 1, "{top}");
    assert!(top["links"].to_string().contains("members=false"), "{top}");
    let (code, err) = get(c, &format!("{base}/jobs?members=no")).await;
    assert_eq!(code, 400, "{err}");
    assert!(err.to_string().contains("\"members\""), "{err}");
}

async fn check_finished(c: &reqwest::Client, base: &str, id: &str, members: usize) {
    use crate::service::get;
    let (code, res) = get(c, &format!("{base}/jobs/{id}/results")).await;
    assert_eq!(code, 200, "{res}");
    let f = &res["fragility"];
    assert_eq!(f["members_total"], members, "{f}");
    assert_eq!(f["members_finished"], members, "{f}");
    assert_eq!(f["members_failed"], 0, "{f}");
    let listed = res["members"].as_array().unwrap();
    assert_eq!(listed.len(), members);
    for (k, m) in listed.iter().enumerate() {
        assert_eq!(m["status"], "successful", "{m}");
        let (_, j) = get(c, m["href"].as_str().unwrap()).await;
        assert_eq!(j["status"], "successful", "{j}");
        // the member's failure head is its own summary's
        let (_, r) = get(c, &format!("{}/results", m["href"].as_str().unwrap())).await;
        assert_eq!(
            f["members"][k]["failure_head_difference_m"],
            r["summary"]["failure_head_difference_m"]
        );
    }
    let csv = c
        .get(res["fragility_csv"]["href"].as_str().unwrap())
        .send()
        .await
        .unwrap();
    assert_eq!(csv.status().as_u16(), 200);
    let text = csv.text().await.unwrap();
    assert!(
        text.starts_with("head_difference_m,upstream_level_m"),
        "{text}"
    );
    // the Delft-FEWS form: one series a curve along the rise, its first-failure series the
    // JSON curve's probabilities
    let r = c
        .get(format!(
            "{base}/jobs/{id}/fragility?format=pi-xml&t0=2026-12-13T06:00:00Z"
        ))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let xml = r.text().await.unwrap();
    let curve = pi_events(&xml, "structure", "failure_probability");
    let levels = pi_events(&xml, "structure", "head_difference");
    assert!(!curve.is_empty());
    assert_eq!(curve.len(), levels.len());
    let points = f["failure"]["points"].as_array().unwrap();
    for ((_, _, v), (_, _, h)) in curve.iter().zip(&levels) {
        let point = points
            .iter()
            .find(|p| (p["head_difference_m"].as_f64().unwrap() - h).abs() < 1e-9)
            .unwrap();
        let p = point["probability"].as_f64().unwrap_or(-999.0);
        assert!((v - p).abs() < 1e-12, "{v} {p} at {h}");
    }
    assert!(curve[0].0.starts_with("2026-12-13"), "{:?}", curve[0]);
    let bad = c
        .get(format!("{base}/jobs/{id}/fragility?format=netcdf"))
        .send()
        .await
        .unwrap();
    assert_eq!(bad.status().as_u16(), 400);
}

/// The events `(date, time, value)` of the PI-XML series at `location` of `parameter`.
fn pi_events(xml: &str, location: &str, parameter: &str) -> Vec<(String, String, f64)> {
    let doc = roxmltree::Document::parse(xml).unwrap();
    let text = |n: roxmltree::Node, name: &str| {
        n.descendants()
            .find(|c| c.tag_name().name() == name)
            .and_then(|c| c.text())
            .map(String::from)
    };
    let series: Vec<_> = doc
        .descendants()
        .filter(|n| n.tag_name().name() == "series")
        .filter(|n| {
            text(*n, "locationId").as_deref() == Some(location)
                && text(*n, "parameterId").as_deref() == Some(parameter)
        })
        .collect();
    assert_eq!(series.len(), 1, "{location} {parameter} in {xml}");
    series[0]
        .children()
        .filter(|n| n.tag_name().name() == "event")
        .map(|n| {
            (
                n.attribute("date").unwrap().to_string(),
                n.attribute("time").unwrap().to_string(),
                n.attribute("value").unwrap().parse().unwrap(),
            )
        })
        .collect()
}

/// The Delft-FEWS form of the curves: each grid point at the time the rise first reached its
/// H (the members' median, linear between samples), the probabilities those of the curve, the
/// levels beside them; a point reached no later than the one before is left out.
#[test]
fn the_curves_go_to_pi_xml_along_the_rise() {
    use levee::run::{ProbeSample, Stage};
    // a rise of 0.01 m/s from t = 100 s, sampled every 10 s, to `top`
    let rise = |top: f64| -> Vec<ProbeSample> {
        let mut seepage = ProbeSample::new(Stage::Seepage, 50.0);
        seepage.head_difference_m = 0.0;
        let mut v = vec![seepage];
        let mut k = 0;
        loop {
            let h = 0.1 * k as f64;
            if h > top + 1e-9 {
                break;
            }
            let mut p = ProbeSample::new(Stage::Rise, 100.0 + 10.0 * k as f64);
            p.head_difference_m = h;
            p.downstream_level_m = 1.5;
            v.push(p);
            k += 1;
        }
        v
    };
    assert_eq!(fragility::first_reached(&rise(1.0), 0.25), Some(25.0));
    assert_eq!(fragility::first_reached(&rise(1.0), 0.0), Some(0.0));
    assert_eq!(fragility::first_reached(&rise(1.0), 1.2), None);
    assert_eq!(fragility::first_reached(&[], 0.5), None);

    let results = vec![
        member(0, "finished", Some(0.8), 0.8),
        member(1, "finished", None, 2.0),
        member(2, "finished", Some(1.5), 1.5),
    ];
    let f = fragility::from_results("levee-t", results, &[rise(0.8), rise(2.0), rise(1.5)]);
    let g: Vec<f64> = f
        .failure
        .points
        .iter()
        .map(|p| p.head_difference_m)
        .collect();
    assert_eq!(f.rise_time_s.len(), g.len());
    for (h, t) in g.iter().zip(&f.rise_time_s) {
        // every member rises alike: H is reached at H / 0.01 m/s
        assert!((t.unwrap() - h / 0.01).abs() < 1e-9, "{h} {t:?}");
    }
    let xml = fragility::export(
        &f,
        levee::tools::export::Format::PiXml,
        "2026-12-13T06:00:00Z".parse().unwrap(),
    )
    .unwrap();
    let p = pi_events(&xml, "structure", "failure_probability");
    let h = pi_events(&xml, "structure", "head_difference");
    let up = pi_events(&xml, "upstream", "water_level");
    assert_eq!(p.len(), g.len());
    assert_eq!((h.len(), up.len()), (g.len(), g.len()));
    for (k, point) in f.failure.points.iter().enumerate() {
        assert_eq!(p[k].2, point.probability.unwrap(), "{point:?}");
        assert!((h[k].2 - point.head_difference_m).abs() < 1e-12);
        assert!((up[k].2 - (1.5 + point.head_difference_m)).abs() < 1e-12);
        assert_eq!((p[k].0.as_str(), &p[k].1), (h[k].0.as_str(), &h[k].1));
    }
    // H = 1.0 m is reached 100 s into the rise; by then one failure among three members known
    let at = g.iter().position(|x| (x - 1.0).abs() < 1e-9).unwrap();
    assert_eq!(
        (p[at].0.as_str(), p[at].1.as_str()),
        ("2026-12-13", "06:01:40")
    );
    assert!((p[at].2 - 1.0 / 3.0).abs() < 1e-12, "{:?}", p[at]);
    // the band and the fit go along
    let lower = pi_events(&xml, "structure", "failure_probability_lower");
    assert!((lower[at].2 - f.failure.points[at].lower.unwrap()).abs() < 1e-12);
    let fit = pi_events(&xml, "structure", "failure_probability_lognormal");
    assert_eq!(fit.len(), g.len());

    // of two points at one time the later (higher) is kept; one that would go back is dropped
    let mut odd = f.clone();
    odd.rise_time_s[2] = odd.rise_time_s[1];
    odd.rise_time_s[5] = Some(0.5 * odd.rise_time_s[4].unwrap());
    let fewer = fragility::pi_series(&odd);
    let heads = &fewer
        .iter()
        .find(|s| s.parameter_id == "head_difference")
        .unwrap()
        .events;
    assert_eq!(heads.len(), g.len() - 2);
    assert_eq!(heads[1].1, g[2]);
    assert_eq!(heads[4].1, g[6]);
    assert!(heads.windows(2).all(|w| w[1].0 > w[0].0));
}

/// Through the service on SQLite: three members on two workers end once each and the
/// ensemble's results count them; a bad document is refused with every field's pointer and
/// nothing queued; dismissing a running ensemble dismisses its members.
#[test]
fn an_ensemble_runs_through_the_service_and_dismisses_with_its_members() {
    use crate::service::{Server, get, scratch, wait_status};
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let dir = scratch("ensemble");
        let srv = Server::start(&dir, None, 2).await;
        let c = reqwest::Client::new();
        let b = srv.base.clone();

        let (_, procs) = get(&c, &format!("{b}/processes")).await;
        assert!(
            procs["processes"]
                .as_array()
                .unwrap()
                .iter()
                .any(|p| p["id"] == "levee-fragility"),
            "{procs}"
        );

        // bad: every problem named, nothing queued
        let mut bad = tiny_ensemble(0);
        bad["soil"]["density_kg_m3"] = (-1.0).into();
        bad["ensemble"]["perturb"][0]["field"] = "/no/such".into();
        let (code, err) = submit_ensemble(&c, &b, &bad).await;
        assert_eq!(code, 400, "{err}");
        let text = err.to_string();
        for p in [
            "/inputs/ensemble/ensemble/members",
            "/inputs/ensemble/soil/density_kg_m3",
        ] {
            assert!(text.contains(p), "{p} not in {err}");
        }
        let (_, list) = get(&c, &format!("{b}/jobs")).await;
        assert_eq!(list["jobs"].as_array().unwrap().len(), 0, "{list}");

        let (code, info) = submit_ensemble(&c, &b, &tiny_ensemble(3)).await;
        assert_eq!(code, 201, "{info}");
        let id = info["jobID"].as_str().unwrap().to_string();
        let done = wait_status(&c, &b, &id, "successful", Duration::from_secs(120)).await;
        assert_eq!(done["progress"], 100);
        check_finished(&c, &b, &id, 3).await;
        check_job_list(&c, &b, &id, 3).await;

        // an endless ensemble, dismissed while its first member runs
        let mut endless = tiny_ensemble(2);
        endless["water_levels"]["upstream"]["rise_rate_pa_s"] = 0.5.into();
        endless["ensemble"]["perturb"] = serde_json::json!([]);
        endless["ensemble"]["seeds"] = serde_json::json!([1, 2]);
        let (code, info) = submit_ensemble(&c, &b, &endless).await;
        assert_eq!(code, 201, "{info}");
        let id = info["jobID"].as_str().unwrap().to_string();
        wait_status(&c, &b, &id, "running", Duration::from_secs(30)).await;
        let r = c.delete(format!("{b}/jobs/{id}")).send().await.unwrap();
        assert_eq!(r.status().as_u16(), 200);
        let (_, j) = get(&c, &format!("{b}/jobs/{id}")).await;
        assert_eq!(j["status"], "dismissed", "{j}");
        let members = srv
            .svc
            .store
            .members(uuid::Uuid::parse_str(&id).unwrap())
            .await
            .unwrap();
        assert_eq!(members.len(), 2);
        for m in &members {
            wait_status(
                &c,
                &b,
                &m.id.to_string(),
                "dismissed",
                Duration::from_secs(5),
            )
            .await;
        }
        // the dismissed ensemble is not settled again
        tokio::time::sleep(Duration::from_millis(1500)).await;
        let (_, j) = get(&c, &format!("{b}/jobs/{id}")).await;
        assert_eq!(j["status"], "dismissed", "{j}");
        srv.shutdown().await;
        std::fs::remove_dir_all(&dir).ok();
    });
}

/// On the real PostgreSQL, one API node and three worker processes; the worker running a
/// member is killed with SIGKILL. Every member ends successful with exactly one successful
/// attempt, and the ensemble's fragility counts all six.
#[test]
fn an_ensemble_on_a_fleet_survives_a_killed_worker() {
    use crate::common::KillOnDrop;
    use crate::service::{get, pg_database, pg_drop, scratch, wait_status};
    use levee::service::store::JobStore;
    let rt = tokio::runtime::Runtime::new().unwrap();
    let Some((url, name)) = rt.block_on(pg_database()) else {
        crate::common::skipped(
            "ensemble::an_ensemble_on_a_fleet_survives_a_killed_worker",
            "LEVEE_TEST_PG_URL is not set (the fleet needs PostgreSQL)",
        );
        return;
    };
    let dir = scratch("ensemble-fleet");
    let spawn = |args: &[&str]| crate::fleet::levee(args, &dir);
    let (api, base, _) = crate::fleet::api_node(&rt, &url, &dir);
    let c = reqwest::Client::new();
    let worker_args = ["worker", "--database", &url, "--lease-s", "2"];
    let mut workers: Vec<KillOnDrop> = (0..3).map(|_| spawn(&worker_args)).collect();
    let (code, info) = rt.block_on(submit_ensemble(&c, &base, &tiny_ensemble(6)));
    assert_eq!(code, 201, "{info}");
    let id = info["jobID"].as_str().unwrap().to_string();
    let store = rt
        .block_on(levee::service::store::SqlStore::open(&url))
        .unwrap();
    let parent = uuid::Uuid::parse_str(&id).unwrap();
    let killed = rt.block_on(async {
        let t = std::time::Instant::now();
        loop {
            assert!(t.elapsed() < Duration::from_secs(60), "a member runs");
            for m in store.members(parent).await.unwrap() {
                let Some(w) = m.worker.filter(|_| m.status.as_str() == "running") else {
                    continue;
                };
                let pid: u32 = w
                    .split('/')
                    .next()
                    .and_then(|h| h.rsplit('-').next())
                    .and_then(|p| p.parse().ok())
                    .unwrap();
                if let Some(k) = workers.iter().position(|c| c.id() == pid) {
                    let mut child = workers.remove(k);
                    child.kill().unwrap();
                    child.wait().unwrap();
                    return m.id;
                }
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    });
    rt.block_on(async {
        wait_status(&c, &base, &id, "successful", Duration::from_secs(240)).await;
        check_finished(&c, &base, &id, 6).await;
        check_job_list(&c, &base, &id, 6).await;
        let (_, j) = get(&c, &format!("{base}/jobs/{id}")).await;
        assert_eq!(j["progress"], 100, "{j}");
        for m in store.members(parent).await.unwrap() {
            let a = store.attempts(m.id).await.unwrap();
            let wins = a
                .iter()
                .filter(|x| x.outcome.as_deref() == Some("successful"))
                .count();
            assert_eq!(wins, 1, "member {} succeeded exactly once: {a:?}", m.id);
            if m.id == killed {
                assert!(a.len() >= 2, "the killed member was taken over: {a:?}");
                assert_eq!(a[0].outcome.as_deref(), Some("lease expired"));
            }
        }
    });
    drop(workers);
    drop(api);
    rt.block_on(pg_drop(&name));
    std::fs::remove_dir_all(&dir).ok();
}

/// The curves fill in as members end: with one worker and three members run one after the
/// other, `GET /jobs/{id}/fragility` answers, while the ensemble runs, the curves of the
/// members that have ended, each member with its job's live status.
#[test]
fn the_fragility_fills_in_while_the_ensemble_runs() {
    use crate::service::{Server, get, scratch, wait_status};
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let dir = scratch("ensemble-interim");
        let srv = Server::start(&dir, None, 1).await;
        let c = reqwest::Client::new();
        let b = srv.base.clone();
        let mut doc = tiny_ensemble(3);
        doc["ensemble"]["perturb"][0]["min"] = 250.into();
        doc["ensemble"]["perturb"][0]["max"] = 300.into();
        let (code, info) = submit_ensemble(&c, &b, &doc).await;
        assert_eq!(code, 201, "{info}");
        let id = info["jobID"].as_str().unwrap().to_string();
        let t = std::time::Instant::now();
        let mut seen = None;
        loop {
            let (_, j) = get(&c, &format!("{b}/jobs/{id}")).await;
            if j["status"] == "successful" {
                break;
            }
            let (code, f) = get(&c, &format!("{b}/jobs/{id}/fragility")).await;
            let finished = f["members_finished"].as_u64().unwrap_or(0);
            if j["status"] == "running" && code == 200 && (1..3).contains(&finished) {
                seen = Some(f);
            }
            assert!(t.elapsed() < Duration::from_secs(180), "{j}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let f = seen.expect("the curves of the members that had ended, while it ran");
        let members = f["members"].as_array().unwrap();
        assert_eq!(members.len(), 3);
        let finished = members.iter().filter(|m| m["status"] == "finished").count();
        assert_eq!(finished as u64, f["members_finished"].as_u64().unwrap());
        for m in members {
            let job = m["job"]["status"].as_str().unwrap();
            // a finished member's job is successful; the others are queued or running
            if m["status"] == "finished" {
                assert_eq!(job, "successful", "{m}");
            } else {
                assert!(["accepted", "running", "successful"].contains(&job), "{m}");
            }
        }
        assert!(f["failure"]["points"].as_array().unwrap().len() > 1, "{f}");
        wait_status(&c, &b, &id, "successful", Duration::from_secs(5)).await;
        srv.shutdown().await;
        std::fs::remove_dir_all(&dir).ok();
    });
}

/// A probe's band counts a member only where its rise has a sample: from the H its rise
/// started at to the H it reached; between those, its first sample at or above H.
#[test]
fn probe_bands_cover_each_members_rise_only() {
    use levee::run::{ProbeSample, Stage};
    let rise = |h: f64, settlement: f64| {
        let mut p = ProbeSample::new(Stage::Rise, h);
        p.head_difference_m = h;
        p.settlement_m = settlement;
        p
    };
    let mut seepage = ProbeSample::new(Stage::Seepage, 0.0);
    seepage.head_difference_m = 0.0;
    let a = vec![
        seepage.clone(),
        rise(0.5, 0.1),
        rise(1.0, 0.2),
        rise(1.5, 0.3),
    ];
    let b = vec![seepage, rise(1.0, 1.0), rise(2.0, 2.0)];
    let band = fragility::band(&[&a, &b], &[0.0, 0.75, 1.0, 1.75, 3.0], |p| {
        Some(p.settlement_m)
    });
    let want = [
        (0, None),
        (1, Some(0.2)),
        (2, Some(0.6)),
        (1, Some(2.0)),
        (0, None),
    ];
    for (p, (n, median)) in band.iter().zip(want) {
        assert_eq!(p.members, n, "{p:?}");
        match (p.p50, median) {
            (Some(a), Some(b)) => assert!((a - b).abs() < 1e-12, "{p:?}"),
            (a, b) => assert_eq!(a, b, "{p:?}"),
        }
    }
    assert!((band[2].p10.unwrap() - 0.28).abs() < 1e-12, "{:?}", band[2]);
}
