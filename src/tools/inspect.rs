//! `levee inspect FILE.mcap`: what a trajectory holds: channels with their schemas and message
//! counts, the time range, the metadata records, the attachments, and the events.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::Path;

use super::error::{Result, ToolError};

/// The report on one file.
pub fn inspect(path: &Path) -> Result<String> {
    let bytes = crate::files::read_limited(path, crate::files::MAX_TRAJECTORY_BYTES, "trajectory")?;
    if bytes.len() < 8 || &bytes[..8] != b"\x89MCAP0\r\n" {
        return Err(ToolError::invalid(format!(
            "{} is not an MCAP file (it does not start with the MCAP magic)",
            path.display()
        )));
    }
    let summary = mcap::Summary::read(&bytes)
        .map_err(|e| {
            ToolError::mcap(path)(e).context(format!(
                "{}: unreadable summary: it may be truncated; `levee recover` rewrites it",
                path.display()
            ))
        })?
        .ok_or_else(|| {
            ToolError::invalid(format!(
                "{} has no summary section: it may be truncated; `levee recover` rewrites it",
                path.display()
            ))
        })?;
    let mut o = String::new();
    let _ = writeln!(o, "file: {} ({} bytes)", path.display(), bytes.len());
    let mut counts: BTreeMap<u16, u64> = BTreeMap::new();
    let (mut t0, mut t1) = (u64::MAX, 0u64);
    let mut events = Vec::new();
    for m in crate::run::output::mcap::messages(&bytes, false) {
        let m = m.map_err(|e| {
            ToolError::mcap(path)(e).context(format!("{}: a damaged record", path.display()))
        })?;
        *counts.entry(m.channel.id).or_default() += 1;
        t0 = t0.min(m.log_time);
        t1 = t1.max(m.log_time);
        if m.channel.topic == "/events" {
            events.push(String::from_utf8_lossy(&m.data).into_owned());
        }
    }
    let mut channels: Vec<_> = summary.channels.values().collect();
    channels.sort_by_key(|c| c.id);
    let _ = writeln!(o, "channels:");
    for c in channels {
        let schema = c
            .schema
            .as_ref()
            .map(|s| format!("{} ({})", s.name, s.encoding))
            .unwrap_or_else(|| "no schema".into());
        let _ = writeln!(
            o,
            "  {:<12} {:<6} {:<28} {} messages",
            c.topic,
            c.message_encoding,
            schema,
            counts.get(&c.id).copied().unwrap_or(0)
        );
    }
    if t0 <= t1 {
        let _ = writeln!(
            o,
            "time range: {:.3} s to {:.3} s (prototype)",
            t0 as f64 / 1e9,
            t1 as f64 / 1e9
        );
    } else {
        let _ = writeln!(o, "time range: no messages");
    }
    let _ = writeln!(o, "metadata:");
    for idx in &summary.metadata_indexes {
        let md = mcap::read::metadata(&bytes, idx).map_err(ToolError::mcap(path))?;
        let _ = writeln!(o, "  {}:", md.name);
        for (k, v) in &md.metadata {
            let v = if v.len() > 80 {
                let head: String = v.chars().take(77).collect();
                format!("{head}… ({} bytes)", v.len())
            } else {
                v.clone()
            };
            let _ = writeln!(o, "    {k} = {}", v.replace('\n', " "));
        }
    }
    let _ = writeln!(o, "attachments:");
    for a in &summary.attachment_indexes {
        let _ = writeln!(o, "  {} ({}, {} bytes)", a.name, a.media_type, a.data_size);
    }
    let _ = writeln!(o, "events:");
    for e in events {
        let _ = writeln!(o, "  {e}");
    }
    Ok(o)
}
