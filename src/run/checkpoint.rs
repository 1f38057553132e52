//! Checkpoints: the full state of a world (DEM, or DEM coupled with the fluid) as bytes, so
//! that a run resumed from one continues bitwise as if it had never stopped.
//!
//! The encoding is `postcard` (compact binary serde; every `f64` is stored as its exact bits)
//! behind an 8-byte magic and a format version. Everything that influences later steps is in
//! it: particle records in their current storage order, the neighbour list with its contact
//! history and touching sets, wall contacts, clumps, the fluid fields (including the previous
//! grain share for the storage term, the open shares and the last pressure, the solver's warm
//! start). Rebuild scratch space, which every rebuild overwrites, is left out. Files are written
//! to a temporary name and renamed, so a checkpoint file is always complete.

use std::path::Path;

use anyhow::{Context, Result, anyhow, bail};
use serde::Serialize;
use serde::de::DeserializeOwned;

const MAGIC: &[u8; 8] = b"LEVEECK\0";
/// Format version; bumped whenever the fields of a saved type (physics or run state) change.
pub const VERSION: u32 = 7;

/// Encodes a state.
pub fn to_bytes<T: Serialize>(state: &T) -> Result<Vec<u8>> {
    let mut out = MAGIC.to_vec();
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend(postcard::to_allocvec(state).context("encoding the checkpoint")?);
    Ok(out)
}

/// Decodes a state written by [`to_bytes`] (of the same format version).
pub fn from_bytes<T: DeserializeOwned>(bytes: &[u8]) -> Result<T> {
    if bytes.len() < 12 || &bytes[..8] != MAGIC {
        bail!("not a levee checkpoint");
    }
    let v = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if v != VERSION {
        bail!("checkpoint format {v}, this levee reads format {VERSION}");
    }
    postcard::from_bytes(&bytes[12..]).map_err(|e| {
        anyhow!(
            "decoding the checkpoint ({e}): the file is damaged or cut short, or it was \
             written by a levee build whose state types differ from this one's although the \
             format number is the same (this is levee {}, format {VERSION}); re-run the stage \
             that wrote it with this build",
            env!("CARGO_PKG_VERSION")
        )
    })
}

/// Writes a state to `path` atomically (temporary file, then rename).
pub fn save<T: Serialize>(path: &Path, state: &T) -> Result<()> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, to_bytes(state)?).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))?;
    Ok(())
}

/// Reads a state from `path`.
pub fn load<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    from_bytes(&bytes).with_context(|| format!("reading {}", path.display()))
}
