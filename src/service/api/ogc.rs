//! The OGC API – Processes documents: the landing page, the dashboard, the conformance
//! classes, the OpenAPI document and the processes with their descriptions.

use super::*;

#[derive(serde::Deserialize)]
pub(super) struct LandingQuery {
    f: Option<String>,
}

/// The landing page: JSON for clients, and for a browser (`Accept: text/html`, or `f=html`) a
/// page for a person with the same links, the processes and the latest jobs.
pub(super) async fn landing(
    State((svc, _)): State<AppState>,
    Query(q): Query<LandingQuery>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let html = match q.f.as_deref() {
        Some("html") => true,
        Some("json") => false,
        Some(other) => {
            return Err(invalid(vec![json!({
                "pointer": "f",
                "reason": format!("{:?} is not a format of this page: json or html", other.chars().take(40).collect::<String>()),
            })]));
        }
        None => prefers_html(&headers),
    };
    let b = base(&svc, &headers);
    if html {
        return Ok((
            [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
            landing_html(&b),
        )
            .into_response());
    }
    Ok(Json(json!({
        "title": "levee",
        "description": "Coupled DEM / pore-fluid simulation of flood-induced failure of levees and hydraulic structures (OGC API - Processes).",
        "links": [
            link(format!("{b}/"), "self", "application/json", "this document"),
            link(format!("{b}/?f=html"), "alternate", "text/html", "this document as HTML"),
            link(format!("{b}/api"), "service-desc", "application/vnd.oai.openapi+json;version=3.0", "the API definition"),
            link(format!("{b}/conformance"), &format!("{REL}conformance"), "application/json", "conformance classes"),
            link(format!("{b}/processes"), &format!("{REL}processes"), "application/json", "processes"),
            link(format!("{b}/jobs"), &format!("{REL}job-list"), "application/json", "jobs"),
            link(format!("{b}/dashboard"), "alternate", "text/html", "dashboard"),
        ]
    }))
    .into_response())
}

/// Whether a request's `Accept` header asks for HTML before JSON (as a browser's does).
fn prefers_html(headers: &HeaderMap) -> bool {
    let accept = headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let at = |t: &str| accept.find(t);
    match (at("text/html"), at("application/json")) {
        (Some(h), Some(j)) => h < j,
        (Some(_), None) => true,
        _ => false,
    }
}

/// `s` with the characters HTML gives a meaning escaped.
fn escape_html(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// The landing page for a person: what levee is, where to start, and the API's parts.
fn landing_html(b: &str) -> String {
    let b = escape_html(b);
    let rows = [
        (
            "dashboard",
            "/dashboard",
            "submit a preset or a scenario and watch jobs live: probes against the head difference, the side view, the verdict and every result",
        ),
        (
            "processes",
            "/processes",
            "what the service runs: levee-failure (the simulation, asynchronous), levee-fragility (an ensemble and its fragility curves, asynchronous), levee-screening (the classical design checks, synchronous) and echo",
        ),
        (
            "jobs",
            "/jobs",
            "the job list with statuses and links to results (JSON)",
        ),
        (
            "API definition",
            "/api",
            "the OpenAPI 3.0 document of every route",
        ),
        (
            "conformance",
            "/conformance",
            "the OGC API - Processes conformance classes",
        ),
        (
            "this page as JSON",
            "/?f=json",
            "the landing page for clients",
        ),
    ];
    let mut items = String::new();
    for (name, path, what) in rows {
        items.push_str(&format!(
            "<li><a href=\"{b}{path}\">{name}</a> — {}</li>\n",
            escape_html(what)
        ));
    }
    format!(
        r#"<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>levee</title>
<link rel="alternate" type="application/json" href="{b}/?f=json">
<style>
body {{ font: 16px/1.5 system-ui, sans-serif; max-width: 46rem; margin: 2rem auto; padding: 0 1rem; color: #1d2733; }}
h1 {{ margin-bottom: 0.2rem; }}
.lead {{ color: #4a5868; margin-top: 0; }}
a.start {{ display: inline-block; background: #1f6feb; color: #fff; padding: 0.5rem 1rem; border-radius: 4px; text-decoration: none; }}
li {{ margin: 0.35rem 0; }}
code {{ background: #eef1f4; padding: 0 0.25rem; border-radius: 3px; }}
</style>
</head>
<body>
<h1>levee</h1>
<p class="lead">Coupled DEM / pore-fluid simulation of flood-induced piping, heave and uplift of levees and hydraulic structures, served as an OGC API – Processes.</p>
<p><a class="start" href="{b}/dashboard">Open the dashboard</a></p>
<h2>The API</h2>
<ul>
{items}</ul>
<h2>From a script</h2>
<p>Submit a scenario with <code>POST {b}/processes/levee-failure/execution</code> and a body <code>{{"inputs": {{"scenario": …}}}}</code>; the answer's <code>Location</code> is the job, whose <code>results</code> link gives the summary, the probe series, the plots and the trajectory (MCAP). <code>levee submit SCENARIO --server {b} --follow</code> does the same from the command line.</p>
</body>
</html>
"#
    )
}

/// The dashboard page, with the presets written into it.
pub(super) async fn dashboard() -> Response {
    let presets: Vec<Value> = crate::scenario::presets::PRESETS
        .iter()
        .map(|(n, d, doc)| json!({ "name": n, "description": d, "scenario": doc }))
        .collect();
    let page = include_str!("../dashboard.html").replace(
        "/*PRESETS*/null",
        &Value::Array(presets).to_string().replace("</", "<\\/"),
    );
    ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], page).into_response()
}

pub(super) async fn conformance() -> Json<Value> {
    Json(json!({ "conformsTo": CONFORMANCE }))
}

pub(super) async fn openapi() -> ApiResult<Response> {
    let doc: Value = serde_yaml_ng::from_str(OPENAPI_YAML)
        .map_err(|e| ApiError::internal_msg(format!("api/openapi.yaml: {e}")))?;
    let mut r = Json(doc).into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/vnd.oai.openapi+json;version=3.0"),
    );
    Ok(r)
}

pub(super) fn process_summary(id: &str, b: &str) -> Value {
    let (title, description, control) = if id == FAILURE {
        (
            "Flood-induced failure of a hydraulic structure",
            "Runs a scenario document (api/schemas/scenario.schema.json) through settling, seepage and the rising flood until the structure fails; results: the summary inline and links to the trajectory (MCAP), the probe series and the plots.",
            json!(["async-execute", "dismiss"]),
        )
    } else if id == FRAGILITY {
        (
            "Fragility curves from an ensemble of simulations",
            "Runs an ensemble document (a scenario with an `ensemble` object, api/schemas/ensemble.schema.json: members, seeds, perturbed fields) as member jobs of levee-failure on the worker pool and the fleet; once every member has ended, the fragility from those that finished: P(failure by H) and P(first settlement by H) with Wilson bands, a log-normal fragility fitted with censoring (median and beta with intervals), the probes' spread against H, and the figures. Dismissing it dismisses its members.",
            json!(["async-execute", "dismiss"]),
        )
    } else if id == SCREENING {
        (
            "Screening: classical design checks of a structure",
            "For the same scenario document, in milliseconds: Bligh's creep ratio, Lane's weighted creep ratio, the uplift under the base and the exit gradient at the toe from the flat-floor seepage solution, and Terzaghi's heave safety factor; each with its value at the design flood, its limit, the head at which it reaches it, its formula and its reference.",
            json!(["sync-execute"]),
        )
    } else {
        (
            "Echo",
            "Returns its inputs as outputs of the same names (for the OGC API - Processes test suite).",
            json!(["sync-execute", "async-execute", "dismiss"]),
        )
    };
    json!({
        "id": id,
        "title": title,
        "description": description,
        "version": env!("CARGO_PKG_VERSION"),
        "jobControlOptions": control,
        "outputTransmission": ["value", "reference"],
        "links": [ link(format!("{b}/processes/{id}"), "self", "application/json", "process description") ],
    })
}

pub(super) async fn processes(State((svc, _)): State<AppState>, headers: HeaderMap) -> Json<Value> {
    let b = base(&svc, &headers);
    Json(json!({
        "processes": [process_summary(FAILURE, &b), process_summary(FRAGILITY, &b), process_summary(SCREENING, &b), process_summary(ECHO, &b)],
        "links": [ link(format!("{b}/processes"), "self", "application/json", "processes") ],
    }))
}

pub(super) fn no_process(id: &str) -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "no-such-process",
        "No such process",
        format!(
            "there is no process {id:?}; the processes are {FAILURE}, {FRAGILITY}, {SCREENING} \
             and {ECHO}"
        ),
    )
}

pub(super) async fn process(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    let b = base(&svc, &headers);
    let mut d = match id.as_str() {
        FAILURE | FRAGILITY | SCREENING | ECHO => process_summary(&id, &b),
        _ => return Err(no_process(&id)),
    };
    if id == SCREENING {
        d["inputs"] = json!({
            "scenario": scenario_input("The scenario of levee-failure; its first structure is screened at the highest upstream level.")?,
            "prism_depth_m": {
                "title": "Depth of Terzaghi's prism beside the toe (m)",
                "description": "Half the base length by default.",
                "minOccurs": 0, "maxOccurs": 1,
                "schema": { "type": "number", "exclusiveMinimum": 0 },
            }
        });
        d["outputs"] = json!({
            "screening": { "title": "The checks, their assumptions and the uplift profile", "schema": { "type": "object" } },
        });
    } else if id == FRAGILITY {
        let mut schema: Value = serde_json::from_str(crate::scenario::SCHEMA)?;
        schema["properties"]["ensemble"] = serde_json::from_str(crate::scenario::ensemble::SCHEMA)?;
        if let Some(Value::Array(req)) = schema.get_mut("required") {
            req.push(json!("ensemble"));
        }
        d["inputs"] = json!({
            "ensemble": {
                "title": "Ensemble document",
                "description": "A scenario document with an `ensemble` object beside its fields.",
                "minOccurs": 1, "maxOccurs": 1,
                "schema": schema,
            }
        });
        d["outputs"] = json!({
            "fragility": { "title": "The fragility curves, the fit and the members (fragility.json)", "schema": { "type": "object" } },
            "fragility_csv": { "title": "The curves (CSV)", "schema": { "type": "string", "contentMediaType": "text/csv" } },
            "members": { "title": "The member jobs", "schema": { "type": "array" } },
        });
    } else if id == FAILURE {
        d["inputs"] = json!({
            "scenario": scenario_input("One levee scenario (see `levee preset --list` for examples).")?,
        });
        d["outputs"] = json!({
            "summary": { "title": "Summary (summary.json)", "schema": { "type": "object" } },
            "trajectory": { "title": "Trajectory", "schema": { "type": "string", "contentMediaType": "application/x-mcap" } },
            "probes": { "title": "Probe series", "schema": { "type": "object" } },
            "probes_csv": { "title": "Probe series (CSV)", "schema": { "type": "string", "contentMediaType": "text/csv" } },
        });
        // the figures `levee plot` draws, each as PNG and SVG (`plot_STEM_png`, `plot_STEM_svg`)
        let stems = crate::tools::plot::PROBE_FIGURES
            .iter()
            .chain(std::iter::once(&"particles_side"));
        for stem in stems {
            for (ext, ty) in [("png", "image/png"), ("svg", "image/svg+xml")] {
                d["outputs"][format!("plot_{stem}_{ext}")] = json!({
                    "title": format!("Figure {stem} ({})", ext.to_uppercase()),
                    "schema": { "type": "string", "contentMediaType": ty },
                });
            }
        }
    } else {
        let mut inputs = serde_json::Map::new();
        let mut outputs = serde_json::Map::new();
        for (name, schema) in echo_io() {
            inputs.insert(
                name.to_string(),
                json!({ "title": name, "minOccurs": 0, "maxOccurs": 1, "schema": schema }),
            );
            outputs.insert(name.to_string(), json!({ "title": name, "schema": schema }));
        }
        d["inputs"] = Value::Object(inputs);
        d["outputs"] = Value::Object(outputs);
    }
    Ok(Json(d))
}

/// The `scenario` input of a process description, with the scenario schema.
pub(super) fn scenario_input(description: &str) -> ApiResult<Value> {
    let schema: Value = serde_json::from_str(crate::scenario::SCHEMA)?;
    Ok(json!({
        "title": "Scenario document",
        "description": description,
        "minOccurs": 1, "maxOccurs": 1,
        "schema": schema,
    }))
}

/// The echo process's inputs (each comes back as the output of the same name).
pub(super) fn echo_io() -> Vec<(&'static str, Value)> {
    vec![
        (
            "stringInput",
            json!({ "type": "string", "enum": ["Value1", "Value2", "Value3"] }),
        ),
        (
            "measureInput",
            json!({ "type": "object", "required": ["measurement", "uom"], "properties": { "measurement": { "type": "number" }, "uom": { "type": "string" }, "reference": { "type": "string", "format": "uri" } } }),
        ),
        (
            "dateInput",
            json!({ "type": "string", "format": "date-time" }),
        ),
        (
            "doubleInput",
            json!({ "type": "number", "format": "double", "minimum": 0, "maximum": 10, "default": 5, "exclusiveMaximum": true }),
        ),
        (
            "arrayInput",
            json!({ "type": "array", "minItems": 2, "maxItems": 10, "items": { "type": "integer" } }),
        ),
        (
            "complexObjectInput",
            json!({ "type": "object", "required": ["property1", "property5"], "properties": { "property1": { "type": "string" }, "property2": { "type": "string", "format": "uri" }, "property3": { "type": "number" }, "property4": { "type": "string", "format": "date-time" }, "property5": { "type": "boolean" } } }),
        ),
        ("geometryInput", json!({ "type": "object" })),
        (
            "boundingBoxInput",
            json!({ "type": "object", "required": ["bbox"], "properties": { "bbox": { "type": "array", "items": { "type": "number" } }, "crs": { "type": "string" } } }),
        ),
        (
            "imagesInput",
            json!({ "type": "string", "contentEncoding": "binary", "contentMediaType": "image/tiff; application=geotiff" }),
        ),
        ("featureCollectionInput", json!({ "type": "object" })),
    ]
}
