//! The deployment files: what can be checked without Docker, Kubernetes, systemd or
//! Slurm. The YAML parses and holds the pieces `deploy/README.md` describes, and every `levee`
//! command line in the files is accepted by the binary's own argument parser.

use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_yaml_ng::Value;

fn deploy(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy").join(p)
}

fn read(p: &str) -> String {
    std::fs::read_to_string(deploy(p)).unwrap_or_else(|e| panic!("deploy/{p}: {e}"))
}

fn docs(p: &str) -> Vec<Value> {
    serde_yaml_ng::Deserializer::from_str(&read(p))
        .map(|d| Value::deserialize(d).unwrap_or_else(|e| panic!("deploy/{p}: {e}")))
        .collect()
}

fn strs(v: &Value) -> Vec<String> {
    v.as_sequence()
        .unwrap_or_else(|| panic!("a list: {v:?}"))
        .iter()
        .map(|x| match x {
            Value::String(s) => s.clone(),
            Value::Number(n) => n.to_string(),
            other => panic!("a string: {other:?}"),
        })
        .collect()
}

/// A sample value for a variable the files use in a command line.
fn sample(name: &str) -> &'static str {
    match name {
        "LEVEE_DATABASE_URL" => "postgres://levee@db:5432/levee",
        "LEVEE_DATA_DIR" | "DATA_DIR" => "/var/lib/levee",
        "LEVEE_THREADS_PER_JOB" | "THREADS" => "4",
        "MAX_JOBS" | "LEVEE_MAX_JOBS" => "2",
        "LEVEE_LEASE_S" => "30",
        other => panic!("a command line uses ${other}, which the test does not know"),
    }
}

/// Replaces `${X:-default}` with the default, and `$(X)`, `${X}`, `"$X"`, `$X` with a sample.
fn expand(arg: &str) -> String {
    let a = arg.trim_matches('"');
    if let Some(inner) = a.strip_prefix("${").and_then(|r| r.strip_suffix('}')) {
        return match inner.split_once(":-") {
            Some((_, d)) => d.to_string(),
            None => sample(inner).to_string(),
        };
    }
    if let Some(inner) = a.strip_prefix("$(").and_then(|r| r.strip_suffix(')')) {
        return sample(inner).to_string();
    }
    if let Some(inner) = a.strip_prefix('$') {
        return sample(inner).to_string();
    }
    a.to_string()
}

/// The binary's parser accepts `args` (a subcommand and its options; `--help` stops it before
/// anything runs, after every option before it was parsed and checked).
fn accepted(what: &str, args: &[String]) {
    assert!(
        ["serve", "worker"].contains(&args[0].as_str()),
        "{what}: runs levee {}",
        args[0]
    );
    let expanded: Vec<String> = args.iter().map(|a| expand(a)).collect();
    let out = crate::common::levee()
        .args(&expanded)
        .arg("--help")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{what}: levee {} is refused: {}",
        expanded.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn compose_file_runs_postgres_an_api_node_and_workers_on_one_volume() {
    let d = docs("compose.yaml");
    assert_eq!(d.len(), 1);
    let svc = &d[0]["services"];
    for s in ["postgres", "api", "worker"] {
        assert!(svc[s].is_mapping(), "service {s}");
    }
    assert!(svc["postgres"]["healthcheck"]["test"].is_sequence());
    let api = strs(&svc["api"]["command"]);
    let worker = strs(&svc["worker"]["command"]);
    accepted("compose api", &api);
    accepted("compose worker", &worker);
    let opt = |cmd: &[String], name: &str| {
        cmd.iter()
            .position(|a| a == name)
            .map(|k| cmd[k + 1].clone())
            .unwrap_or_else(|| panic!("{name} in {cmd:?}"))
    };
    assert_eq!(
        opt(&api, "--workers"),
        "0",
        "the API node runs no simulations"
    );
    assert_eq!(
        opt(&api, "--database"),
        opt(&worker, "--database"),
        "one database"
    );
    assert!(opt(&api, "--database").starts_with("postgres://"));
    let dir = opt(&api, "--data-dir");
    assert_eq!(dir, opt(&worker, "--data-dir"), "one data directory");
    for s in ["api", "worker"] {
        let mounts = strs(&svc[s]["volumes"]);
        assert!(
            mounts.iter().any(|m| m == &format!("jobs:{dir}")),
            "{s} mounts the shared volume at {dir}: {mounts:?}"
        );
        assert_eq!(
            svc[s]["depends_on"]["postgres"]["condition"], "service_healthy",
            "{s} waits for the database"
        );
    }
    assert!(d[0]["volumes"]["jobs"].is_mapping());
    assert!(svc["worker"]["deploy"]["replicas"].as_u64().unwrap() >= 1);
}

#[test]
fn kubernetes_manifests_fit_together() {
    let all: Vec<Value> = ["k8s/config.yaml", "k8s/api.yaml", "k8s/worker.yaml"]
        .iter()
        .flat_map(|f| docs(f))
        .collect();
    let find = |kind: &str, name: &str| {
        all.iter()
            .find(|d| d["kind"] == kind && d["metadata"]["name"] == name)
            .unwrap_or_else(|| panic!("a {kind} named {name}"))
            .clone()
    };
    for d in &all {
        assert!(
            d["apiVersion"].is_string() && d["kind"].is_string(),
            "{d:?}"
        );
    }
    let config = find("ConfigMap", "levee-config");
    let secret = find("Secret", "levee-database");
    let pvc = find("PersistentVolumeClaim", "levee-jobs");
    assert!(strs(&pvc["spec"]["accessModes"]).contains(&"ReadWriteMany".to_string()));
    let api = find("Deployment", "levee-api");
    let worker = find("Deployment", "levee-worker");
    let service = find("Service", "levee-api");
    let hpa = find("HorizontalPodAutoscaler", "levee-worker");

    for (what, dep) in [("api", &api), ("worker", &worker)] {
        let labels = dep["spec"]["template"]["metadata"]["labels"]
            .as_mapping()
            .unwrap();
        for (k, v) in dep["spec"]["selector"]["matchLabels"].as_mapping().unwrap() {
            assert_eq!(
                labels.get(k),
                Some(v),
                "{what}: the selector matches the pods"
            );
        }
        let c = &dep["spec"]["template"]["spec"]["containers"][0];
        let args = strs(&c["args"]);
        accepted(&format!("k8s {what}"), &args);
        // every variable the arguments use is defined in the container
        let cm = config["data"].as_mapping().unwrap();
        for a in args.iter().filter(|a| a.starts_with("$(")) {
            let name = &a[2..a.len() - 1];
            let from_env = c["env"]
                .as_sequence()
                .unwrap()
                .iter()
                .any(|e| e["name"].as_str() == Some(name));
            assert!(
                from_env || cm.contains_key(name),
                "{what}: {name} is defined"
            );
        }
        let key = &c["env"][0]["valueFrom"]["secretKeyRef"];
        assert_eq!(key["name"], "levee-database");
        assert!(
            secret["stringData"][key["key"].as_str().unwrap()].is_string(),
            "{what}: the Secret has the key"
        );
        assert_eq!(c["envFrom"][0]["configMapRef"]["name"], "levee-config");
        let vol = &dep["spec"]["template"]["spec"]["volumes"][0];
        assert_eq!(vol["persistentVolumeClaim"]["claimName"], "levee-jobs");
        assert_eq!(c["volumeMounts"][0]["name"], vol["name"]);
        assert_eq!(
            c["volumeMounts"][0]["mountPath"].as_str().unwrap(),
            config["data"]["LEVEE_DATA_DIR"].as_str().unwrap(),
            "{what}: the volume is the data directory"
        );
    }
    let c = &api["spec"]["template"]["spec"]["containers"][0];
    let args = strs(&c["args"]);
    let bind = &args[args.iter().position(|a| a == "--bind").unwrap() + 1];
    let port: u64 = bind.rsplit(':').next().unwrap().parse().unwrap();
    assert_eq!(c["ports"][0]["containerPort"].as_u64(), Some(port));
    assert_eq!(c["livenessProbe"]["httpGet"]["path"], "/healthz");
    assert_eq!(c["readinessProbe"]["httpGet"]["path"], "/readyz");
    for p in ["livenessProbe", "readinessProbe"] {
        assert_eq!(c[p]["httpGet"]["port"].as_u64(), Some(port), "{p} port");
    }
    // the probed routes are routes of the server
    let routes: Vec<&str> = levee::service::api::ROUTES.iter().map(|r| r.1).collect();
    assert!(
        routes.contains(&"/healthz") && routes.contains(&"/readyz"),
        "{routes:?}"
    );
    assert_eq!(
        service["spec"]["ports"][0]["targetPort"].as_u64(),
        Some(port)
    );
    let sel = service["spec"]["selector"].as_mapping().unwrap();
    let labels = api["spec"]["template"]["metadata"]["labels"]
        .as_mapping()
        .unwrap();
    for (k, v) in sel {
        assert_eq!(labels.get(k), Some(v), "the Service selects the API pods");
    }
    assert_eq!(hpa["spec"]["scaleTargetRef"]["kind"], "Deployment");
    assert_eq!(hpa["spec"]["scaleTargetRef"]["name"], "levee-worker");
    assert!(hpa["spec"]["maxReplicas"].as_u64() > hpa["spec"]["minReplicas"].as_u64());
}

#[test]
fn systemd_units_slurm_script_and_dockerfile() {
    for unit in ["systemd/levee-api.service", "systemd/levee-worker@.service"] {
        let text = read(unit);
        for section in ["[Unit]", "[Service]", "[Install]"] {
            assert!(text.contains(section), "{unit}: {section}");
        }
        let exec = text
            .lines()
            .find_map(|l| l.strip_prefix("ExecStart="))
            .unwrap_or_else(|| panic!("{unit}: ExecStart"));
        let mut words = exec.split_whitespace();
        assert_eq!(words.next(), Some("/usr/local/bin/levee"), "{unit}");
        let args: Vec<String> = words.map(String::from).collect();
        accepted(unit, &args);
        assert!(
            text.contains("KillSignal=SIGTERM"),
            "{unit}: stops with SIGTERM"
        );
    }

    let script = read("slurm/levee-workers.sbatch");
    assert!(script.starts_with("#!/bin/bash\n"));
    let sbatch: Vec<&str> = script
        .lines()
        .filter(|l| l.starts_with("#SBATCH"))
        .collect();
    assert!(
        sbatch.iter().any(|l| l.contains("--signal=TERM@")),
        "the workers get SIGTERM before the time limit: {sbatch:?}"
    );
    let joined = script.replace("\\\n", " ");
    let srun = joined
        .lines()
        .find(|l| l.trim_start().starts_with("srun "))
        .expect("an srun line");
    let words: Vec<String> = srun.split_whitespace().map(String::from).collect();
    let k = words
        .iter()
        .position(|w| w == "worker")
        .expect("srun runs levee worker");
    accepted("slurm", &words[k..]);
    if let Ok(out) = std::process::Command::new("bash")
        .arg("-n")
        .arg(deploy("slurm/levee-workers.sbatch"))
        .output()
    {
        assert!(
            out.status.success(),
            "bash -n: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }

    let docker = read("Dockerfile");
    let froms: Vec<&str> = docker.lines().filter(|l| l.starts_with("FROM ")).collect();
    assert!(froms.len() >= 2, "a multi-stage build: {froms:?}");
    let stage = froms[0].rsplit(' ').next().unwrap();
    assert!(
        docker.contains(&format!("COPY --from={stage} ")),
        "the runtime stage takes the binary from the {stage} stage"
    );
    let cmd = docker
        .lines()
        .find_map(|l| l.strip_prefix("CMD "))
        .expect("a CMD");
    let args: Vec<String> = serde_json::from_str(cmd).unwrap();
    accepted("Dockerfile CMD", &args);
    assert!(docker.contains("ENTRYPOINT [\"/usr/local/bin/levee\"]"));
}
