//! The OGC API – Processes documents: the landing page, the dashboard, the conformance
//! classes, the OpenAPI document and the processes with their descriptions.

use super::*;

pub(super) async fn landing(State((svc, _)): State<AppState>, headers: HeaderMap) -> Json<Value> {
    let b = base(&svc, &headers);
    Json(json!({
        "title": "levee",
        "description": "Coupled DEM / pore-fluid simulation of flood-induced failure of levees and hydraulic structures (OGC API - Processes).",
        "links": [
            link(format!("{b}/"), "self", "application/json", "this document"),
            link(format!("{b}/api"), "service-desc", "application/vnd.oai.openapi+json;version=3.0", "the API definition"),
            link(format!("{b}/conformance"), &format!("{REL}conformance"), "application/json", "conformance classes"),
            link(format!("{b}/processes"), &format!("{REL}processes"), "application/json", "processes"),
            link(format!("{b}/jobs"), &format!("{REL}job-list"), "application/json", "jobs"),
            link(format!("{b}/dashboard"), "alternate", "text/html", "dashboard"),
        ]
    }))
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
        "processes": [process_summary(FAILURE, &b), process_summary(SCREENING, &b), process_summary(ECHO, &b)],
        "links": [ link(format!("{b}/processes"), "self", "application/json", "processes") ],
    }))
}

pub(super) fn no_process(id: &str) -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "no-such-process",
        "No such process",
        format!("there is no process {id:?}; the processes are {FAILURE}, {SCREENING} and {ECHO}"),
    )
}

pub(super) async fn process(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Json<Value>> {
    let b = base(&svc, &headers);
    let mut d = match id.as_str() {
        FAILURE | SCREENING | ECHO => process_summary(&id, &b),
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
