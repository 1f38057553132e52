//! `levee recover FILE -o OUT`: rewrites every complete record of a truncated trajectory (a
//! run killed mid-way, a copy cut short) into a valid MCAP file: the metadata records and
//! attachments written before the cut, and the messages of every chunk that is whole. The
//! writer flushes a chunk at every stage end and every 64 probe samples, so a killed run loses
//! at most its last chunk.

use std::collections::HashMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use super::error::{Result, ToolError};
use mcap::read::{LinearReader, Options};
use mcap::records::Record;

/// What was saved.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Recovered {
    /// Messages rewritten.
    pub messages: u64,
    /// Metadata records rewritten.
    pub metadata: u64,
    /// Attachments rewritten.
    pub attachments: u64,
    /// Whether the input ended before its footer (it was truncated).
    pub truncated: bool,
}

/// Recovers `input` into `output` (written as `output.partial`, then renamed).
pub fn recover(input: &Path, output: &Path) -> Result<Recovered> {
    let bytes =
        crate::files::read_limited(input, crate::files::MAX_TRAJECTORY_BYTES, "trajectory")?;
    if bytes.len() < 8 || &bytes[..8] != b"\x89MCAP0\r\n" {
        return Err(ToolError::invalid(format!(
            "{} is not an MCAP file (it does not start with the MCAP magic)",
            input.display()
        )));
    }
    let tmp = output.with_extension("mcap.partial");
    let f = BufWriter::new(File::create(&tmp).map_err(ToolError::io("creating", &tmp))?);
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_level(crate::run::output::mcap::ZSTD_LEVEL)
        .create(f)
        .map_err(ToolError::mcap(&tmp))?;
    let mut out = Recovered::default();
    let opts = Options::IgnoreEndMagic.into();
    let mut saw_footer = false;
    for rec in LinearReader::new_with_options(&bytes, opts).map_err(ToolError::mcap(input))? {
        match rec {
            Ok(Record::Metadata(m)) => {
                w.write_metadata(&m).map_err(ToolError::mcap(&tmp))?;
                out.metadata += 1;
            }
            Ok(Record::Attachment { header, data, .. }) => {
                w.attach(&mcap::Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name,
                    media_type: header.media_type,
                    data,
                })
                .map_err(ToolError::mcap(&tmp))?;
                out.attachments += 1;
            }
            Ok(Record::Footer(_)) => saw_footer = true,
            Ok(_) => {}
            Err(_) => break,
        }
    }
    let mut channels: HashMap<u16, u16> = HashMap::new();
    for m in crate::run::output::mcap::messages(&bytes, true) {
        let Ok(m) = m else { break };
        let id = match channels.get(&m.channel.id) {
            Some(&id) => id,
            None => {
                let schema = match &m.channel.schema {
                    Some(s) => w
                        .add_schema(&s.name, &s.encoding, &s.data)
                        .map_err(ToolError::mcap(&tmp))?,
                    None => 0,
                };
                let id = w
                    .add_channel(
                        schema,
                        &m.channel.topic,
                        &m.channel.message_encoding,
                        &m.channel.metadata,
                    )
                    .map_err(ToolError::mcap(&tmp))?;
                channels.insert(m.channel.id, id);
                id
            }
        };
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: id,
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            },
            &m.data,
        )
        .map_err(ToolError::mcap(&tmp))?;
        out.messages += 1;
    }
    w.finish().map_err(ToolError::mcap(&tmp))?;
    drop(w);
    std::fs::rename(&tmp, output).map_err(ToolError::io("renaming to", output))?;
    out.truncated = !saw_footer;
    Ok(out)
}
