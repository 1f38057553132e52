//! The presets tell the truth: what a preset's description says its run shows, its run shows.

use levee::run::RunOptions;
use levee::scenario::presets::PRESETS;
use levee::scenario::{Limits, Scenario};

use crate::common::with_threads;

/// The number (metres) that follows `after` in `text`.
fn metres_after(text: &str, after: &str) -> f64 {
    let rest = &text[text
        .find(after)
        .unwrap_or_else(|| panic!("{after:?} in {text:?}"))
        + after.len()..];
    let num: String = rest
        .chars()
        .take_while(|c| c.is_ascii_digit() || *c == '.')
        .collect();
    num.parse()
        .unwrap_or_else(|_| panic!("a number after {after:?}: {rest:?}"))
}

/// quick-levee runs the story its description names, read from the description itself: the
/// first settlement and the failure (by tilt, the settlement under the failure's) at the head
/// differences it quotes, to the 0.1 m it rounds them to. The run is deterministic (the same
/// bits for any thread count), so this is its outcome, not a sample of it.
#[test]
fn quick_levee_shows_what_its_description_says() {
    let doc = PRESETS.iter().find(|p| p.0 == "quick-levee").unwrap().2;
    let s = Scenario::parse(doc.as_bytes(), &Limits::default()).unwrap();
    let text = &s.spec.description;
    let first = metres_after(text, "first settlement at a head difference of ");
    let failure = metres_after(text, "failure (tilt over 5 degrees) at ");
    let dir = std::env::temp_dir().join(format!("levee-preset-quick-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let summary = with_threads(2, || {
        levee::run::run(&s, &dir, &RunOptions::default(), &mut |_| {}).unwrap()
    });
    let got_first = summary.first_settlement_head_difference_m.unwrap();
    let got_failure = summary.failure_head_difference_m.expect("it fails");
    assert!(
        (got_first - first).abs() <= 0.05,
        "first settlement at H = {got_first:.3} m, the description says {first} m"
    );
    assert!(
        (got_failure - failure).abs() <= 0.05,
        "failure at H = {got_failure:.3} m, the description says {failure} m"
    );
    let criteria = &s.spec.failure;
    assert!(summary.final_tilt_deg.unwrap() >= criteria.failure_tilt_deg);
    assert!(summary.final_settlement_m.unwrap() < criteria.failure_settlement_m);
    std::fs::remove_dir_all(&dir).ok();
}
