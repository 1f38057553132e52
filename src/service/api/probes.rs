//! A job's probe series: JSON columns, the CSV as written, or the Delft-FEWS and long-CSV
//! exports.

use super::*;

#[derive(serde::Deserialize)]
pub(super) struct FormatQuery {
    pub(super) f: Option<String>,
    /// `pi-xml`, `pi-json`, `csv-long` (or `json`, `csv`: the same as `f`).
    pub(super) format: Option<String>,
    /// T0 of a Delft-FEWS export (RFC 3339).
    t0: Option<String>,
}

pub(super) async fn probes(
    State((svc, _)): State<AppState>,
    Path(id): Path<String>,
    Query(fq): Query<FormatQuery>,
    req: Request,
) -> ApiResult<Response> {
    let p = job_file(&svc, &asker(&req), &id, "probes.csv").await?;
    let text = tokio::fs::read_to_string(&p).await?;
    // `f` is json or csv wherever it is given; `format` (the exports' name) says more and
    // wins where both are given
    if let Some(f) = fq.f.as_deref()
        && f != "json"
        && f != "csv"
    {
        return Err(invalid(vec![
            json!({ "pointer": "f", "reason": format!("{:?}: f is json or csv (format names the exports)", f.chars().take(40).collect::<String>()) }),
        ]));
    }
    let name = fq.format.as_deref().or(fq.f.as_deref());
    // a T0 is checked wherever it is given, even for a format that does not use it
    let t0 = match fq.t0.as_deref() {
        Some(t) => crate::tools::export::parse_t0(t)
            .map_err(|e| invalid(vec![json!({ "pointer": "t0", "reason": format!("{e:#}") })]))?,
        None => jiff::Timestamp::UNIX_EPOCH,
    };
    if let Some(fmt) = name.and_then(crate::tools::export::Format::parse) {
        let series = crate::tools::export::series_of_csv(&text)?;
        let body = crate::tools::export::write(&series, fmt, t0, &format!("levee job {id}"))
            .map_err(|e| invalid(vec![json!({ "pointer": "t0", "reason": format!("{e}") })]))?;
        return Ok(([(header::CONTENT_TYPE, fmt.media_type())], body).into_response());
    }
    match name {
        Some("csv") => {
            Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], text).into_response())
        }
        None | Some("json") => {
            let samples = crate::run::probes::read_csv(&text)?;
            let series = crate::run::probes::column_series(&samples);
            Ok(Json(json!({ "jobID": id, "units": "prototype (see the column names)", "series": series })).into_response())
        }
        Some(other) => Err(invalid(vec![
            json!({ "pointer": "format", "reason": format!("{other:?}: the formats are json, csv, pi-xml, pi-json and csv-long") }),
        ])),
    }
}
