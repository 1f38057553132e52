//! A corpus of damaged inputs for every command that reads files: each kind the command line
//! reads (scenario, checkpoint, trajectory, probe table, Delft-FEWS run and series files),
//! truncated, bit-flipped, overwritten with junk, oversized and replaced by a device, is given
//! to each command that reads it under a 4 GB address-space limit. Every answer must be a
//! clean one: exit 0, 1 or 2, a message on standard error when it is not 0, never a panic,
//! an abort or a signal.

use std::path::{Path, PathBuf};
use std::process::Command;

/// A finished tiny run to take the files from (made once).
fn fixture() -> &'static Path {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let d = std::env::temp_dir().join(format!("levee-corpus-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        let scenario = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));
        let out = crate::common::levee()
            .args(["run", &scenario, "--out"])
            .arg(d.join("run"))
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        d
    })
}

/// The damaged versions of `good`: cut at a third and two thirds, nine single-bit flips
/// spread over it, and three 16-byte windows of 0xff.
fn damaged(good: &[u8]) -> Vec<(String, Vec<u8>)> {
    let n = good.len();
    let mut out = vec![
        ("cut at 1/3".to_string(), good[..n / 3].to_vec()),
        ("cut at 2/3".to_string(), good[..2 * n / 3].to_vec()),
    ];
    for k in 0..9 {
        let at = 8 + k * (n - 9) / 8;
        let mut b = good.to_vec();
        b[at] ^= 1 << (k % 8);
        out.push((format!("bit {} of byte {at} flipped", k % 8), b));
    }
    for k in 0..3 {
        let at = (k + 1) * n / 4;
        let mut b = good.to_vec();
        for x in b.iter_mut().skip(at).take(16) {
            *x = 0xff;
        }
        out.push((format!("16 bytes of 0xff at {at}"), b));
    }
    out
}

/// Runs levee with `args` under the address-space limit and checks that it answers cleanly.
fn clean(what: &str, args: &[&str]) {
    let out = Command::new("sh")
        .arg("-c")
        .arg("ulimit -v 4000000; exec \"$@\"")
        .arg("levee")
        .arg(env!("CARGO_BIN_EXE_levee"))
        .args(args)
        .env("LEVEE_DEPOSITS", "off")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let code = out.status.code();
    assert!(
        matches!(code, Some(0..=2)),
        "{what}: levee {args:?} ended with {:?}: {err}",
        out.status
    );
    assert!(
        !err.contains("panicked"),
        "{what}: levee {args:?} panicked: {err}"
    );
    if code != Some(0) {
        assert!(
            !err.trim().is_empty(),
            "{what}: levee {args:?} failed without a word"
        );
    }
}

/// The offsets of the top-level chunk records of an MCAP file.
fn chunk_offsets(bytes: &[u8]) -> Vec<usize> {
    let mut out = Vec::new();
    let mut at = 8;
    while at + 9 <= bytes.len() {
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        if op == 0x06 {
            out.push(at);
        }
        if op == 0x0f {
            break; // data end
        }
        at += 9 + len;
    }
    out
}

/// A sparse file one byte larger than `limit` (no disk used).
fn oversized(path: &Path, limit: u64) {
    let f = std::fs::File::create(path).unwrap();
    f.set_len(limit + 1).unwrap();
}

#[test]
fn damaged_inputs_get_clean_errors() {
    let fx = fixture();
    let run = fx.join("run");
    let work = fx.join("work");
    std::fs::create_dir_all(&work).unwrap();
    let scenario = format!("{}/tests/data/tiny-levee.json", env!("CARGO_MANIFEST_DIR"));

    // scenarios: validate, and run (to the end of the first stage)
    let good = std::fs::read(&scenario).unwrap();
    let f = work.join("scenario.json");
    let mut cases = damaged(&good);
    cases.push(("empty".into(), Vec::new()));
    for (what, bytes) in &cases {
        std::fs::write(&f, bytes).unwrap();
        let s = f.to_str().unwrap();
        clean(what, &["validate", s]);
        let out = work.join("out-scenario");
        let _ = std::fs::remove_dir_all(&out);
        clean(
            what,
            &[
                "run",
                s,
                "--out",
                out.to_str().unwrap(),
                "--stop-after",
                "settle_1g",
            ],
        );
    }
    oversized(&f, levee::files::MAX_SCENARIO_BYTES);
    clean("an oversized scenario", &["validate", f.to_str().unwrap()]);
    clean("a device as the scenario", &["validate", "/dev/zero"]);

    // checkpoints: a run from a damaged one
    let good = std::fs::read(run.join("checkpoints/settle_1g.ckpt")).unwrap();
    let f = work.join("damaged.ckpt");
    let from = |what: &str, path: &str| {
        let out = work.join("out-ckpt");
        let _ = std::fs::remove_dir_all(&out);
        clean(
            what,
            &[
                "run",
                &scenario,
                "--out",
                out.to_str().unwrap(),
                "--from",
                path,
                "--stop-after",
                "settle_ng",
            ],
        );
    };
    for (what, bytes) in damaged(&good) {
        std::fs::write(&f, &bytes).unwrap();
        from(&what, f.to_str().unwrap());
    }
    from("a device as the checkpoint", "/dev/zero");

    // trajectories: inspect and recover, also with a chunk announcing an uncompressed size of
    // exabytes (which made the `mcap` crate's reader abort on its allocation)
    let good = std::fs::read(run.join("trajectory.mcap")).unwrap();
    let f = work.join("damaged.mcap");
    let rec = work.join("recovered.mcap");
    let mut cases = damaged(&good);
    let chunks = chunk_offsets(&good);
    assert!(!chunks.is_empty(), "the trajectory has chunks");
    for at in chunks {
        let mut b = good.clone();
        // opcode, record length, start and end times, then the uncompressed size
        b[at + 9 + 16 + 7] = 0x12;
        cases.push((format!("the chunk at {at} announces exabytes"), b));
    }
    for (what, bytes) in cases {
        std::fs::write(&f, &bytes).unwrap();
        clean(&what, &["inspect", f.to_str().unwrap()]);
        clean(
            &what,
            &["recover", f.to_str().unwrap(), "-o", rec.to_str().unwrap()],
        );
    }
    clean("a device as the trajectory", &["inspect", "/dev/zero"]);
    clean(
        "a device as the trajectory",
        &["recover", "/dev/zero", "-o", rec.to_str().unwrap()],
    );

    // probe tables: plot and export, in a run folder of their own
    let good = std::fs::read(run.join("probes.csv")).unwrap();
    let d = work.join("table");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::copy(run.join("summary.json"), d.join("summary.json")).unwrap();
    let table = |what: &str| {
        let ds = d.to_str().unwrap();
        clean(what, &["plot", ds]);
        for format in ["pi-xml", "pi-json", "csv-long"] {
            clean(what, &["export", ds, "--format", format]);
        }
    };
    for (what, bytes) in damaged(&good) {
        std::fs::write(d.join("probes.csv"), &bytes).unwrap();
        table(&what);
    }
    oversized(&d.join("probes.csv"), levee::files::MAX_TABLE_BYTES);
    table("an oversized probe table");

    // Delft-FEWS: the run file and the series it names (the scenario is refused after both
    // are read, so that nothing runs)
    let fews = work.join("fews");
    std::fs::create_dir_all(fews.join("input")).unwrap();
    std::fs::create_dir_all(fews.join("output")).unwrap();
    std::fs::write(fews.join("scenario.json"), b"{}").unwrap();
    let run_xml = crate::fews::RUN.replace("PARAM", "H.obs");
    let series = crate::fews::SERIES.as_bytes();
    let run_file = fews.join("pi_run.xml");
    for (what, bytes) in damaged(run_xml.as_bytes()) {
        std::fs::write(&run_file, &bytes).unwrap();
        std::fs::write(fews.join("input/upstream.xml"), series).unwrap();
        clean(&what, &["fews-adapter", run_file.to_str().unwrap()]);
    }
    std::fs::write(&run_file, run_xml.as_bytes()).unwrap();
    for (what, bytes) in damaged(series) {
        std::fs::write(fews.join("input/upstream.xml"), &bytes).unwrap();
        clean(&what, &["fews-adapter", run_file.to_str().unwrap()]);
    }
    oversized(
        &fews.join("input/upstream.xml"),
        levee::files::MAX_TABLE_BYTES,
    );
    clean(
        "an oversized series",
        &["fews-adapter", run_file.to_str().unwrap()],
    );
}

/// A command whose reader goes away (`levee export DIR | head`) ends quietly by SIGPIPE, as
/// other command-line tools do; it panicked on the broken pipe before.
#[test]
fn a_closed_pipe_ends_a_command_quietly() {
    use std::io::Read;
    // the run's probe table ten times over (times shifted): an export of half a megabyte, more
    // than a pipe holds
    let run = fixture().join("run");
    let table = fixture().join("long-table");
    std::fs::create_dir_all(&table).unwrap();
    let text = std::fs::read_to_string(run.join("probes.csv")).unwrap();
    let mut lines = text.lines();
    let mut long = format!("{}\n", lines.next().unwrap());
    let rows: Vec<&str> = lines.collect();
    for k in 0..10 {
        for r in &rows {
            let mut c: Vec<String> = r.split(',').map(String::from).collect();
            c[1] = (c[1].parse::<f64>().unwrap() + 100.0 * k as f64).to_string();
            long.push_str(&c.join(","));
            long.push('\n');
        }
    }
    std::fs::write(table.join("probes.csv"), long).unwrap();
    let mut child = crate::common::levee()
        .arg("export")
        .arg(&table)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = [0u8; 100];
    child.stdout.take().unwrap().read_exact(&mut first).unwrap();
    // the pipe is closed here, with most of the export unread
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    use std::os::unix::process::ExitStatusExt;
    assert!(
        out.status.signal() == Some(13) || out.status.success(),
        "{:?}: {err}",
        out.status
    );
}
