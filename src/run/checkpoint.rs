//! Checkpoints: the full state of a world (DEM, or DEM coupled with the fluid) as bytes, so
//! that a run resumed from one continues bitwise as if it had never stopped.
//!
//! The encoding is `postcard` (compact binary serde; every `f64` is stored as its exact bits)
//! behind a header: an 8-byte magic, the format version, the state's length, its XXH3-64
//! checksum (over the label and the state) and a label (a run's scenario identity, [`crate::scenario::Scenario::identity`];
//! 0 for none), so that a file cut short, with bytes appended or with a bit flipped is refused
//! before it is decoded, and a run resumed from a checkpoint of another scenario is refused. Everything that influences later steps is in
//! it: particle records in their current storage order, the neighbour list with its contact
//! history and touching sets, wall contacts, clumps, the fluid fields (including the previous
//! grain share for the storage term, the open shares and the last pressure, the solver's warm
//! start). Rebuild scratch space, which every rebuild overwrites, is left out. Files are written
//! to a temporary name and renamed, so a checkpoint file is always complete.

use std::path::{Path, PathBuf};

use serde::Serialize;
use serde::de::DeserializeOwned;

const MAGIC: &[u8; 8] = b"LEVEECK\0";
/// Format version; bumped whenever the fields of a saved type (physics or run state) change.
pub const VERSION: u32 = 13;

/// Bytes of the header: magic, version, state length, checksum, label.
const HEADER: usize = 8 + 4 + 8 + 8 + 8;

/// Why a checkpoint could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The file could not be read, written or renamed.
    #[error("{what} {}", path.display())]
    Io {
        /// What was being done (`reading`, `writing`, `renaming to`).
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// What failed.
        #[source]
        source: std::io::Error,
    },
    /// The state could not be encoded.
    #[error("encoding the checkpoint: {0}")]
    Encode(postcard::Error),
    /// The bytes are not a levee checkpoint.
    #[error("not a levee checkpoint")]
    NotACheckpoint,
    /// The file holds more or less state than its header announces.
    #[error(
        "the checkpoint is damaged or cut short: its header announces {announced} bytes of \
         state and the file holds {found}; re-run the stage that wrote it"
    )]
    Length {
        /// Bytes the header announces.
        announced: u64,
        /// Bytes the file holds after its header.
        found: u64,
    },
    /// The state's checksum is not the header's.
    #[error(
        "the checkpoint is damaged: its state's checksum is {found:016x}, its header says \
         {expected:016x}; re-run the stage that wrote it"
    )]
    Checksum {
        /// The header's checksum.
        expected: u64,
        /// The state's.
        found: u64,
    },
    /// A checkpoint of another format version.
    #[error("checkpoint format {0}, this levee reads format {VERSION}")]
    Version(u32),
    /// The bytes do not decode.
    #[error(
        "decoding the checkpoint ({0}): the file is damaged or cut short, or it was \
         written by a levee build whose state types differ from this one's although the \
         format number is the same (this is levee {version}, format {VERSION}); re-run the \
         stage that wrote it with this build",
        version = env!("CARGO_PKG_VERSION")
    )]
    Decode(postcard::Error),
    /// A file that could not be read as a checkpoint.
    #[error("reading {}", path.display())]
    In {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: Box<CheckpointError>,
    },
}

/// Encodes a state (with no label).
pub fn to_bytes<T: Serialize>(state: &T) -> Result<Vec<u8>, CheckpointError> {
    to_bytes_labelled(state, 0)
}

/// Encodes a state with a label in its header.
pub fn to_bytes_labelled<T: Serialize>(state: &T, label: u64) -> Result<Vec<u8>, CheckpointError> {
    let payload = postcard::to_allocvec(state).map_err(CheckpointError::Encode)?;
    let mut out = Vec::with_capacity(HEADER + payload.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&checksum(label, &payload).to_le_bytes());
    out.extend_from_slice(&label.to_le_bytes());
    out.extend(payload);
    Ok(out)
}

/// The checksum of a label and a state (XXH3-64 over both).
fn checksum(label: u64, payload: &[u8]) -> u64 {
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    h.update(&label.to_le_bytes());
    h.update(payload);
    h.digest()
}

/// Decodes a state written by [`to_bytes`] (of the same format version).
pub fn from_bytes<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CheckpointError> {
    if bytes.len() < 12 || &bytes[..8] != MAGIC {
        return Err(CheckpointError::NotACheckpoint);
    }
    let v = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if v != VERSION {
        return Err(CheckpointError::Version(v));
    }
    let word = |k: usize| u64::from_le_bytes(bytes[k..k + 8].try_into().expect("8 bytes"));
    if bytes.len() < HEADER {
        return Err(CheckpointError::Length {
            announced: 0,
            found: bytes.len().saturating_sub(12) as u64,
        });
    }
    let (announced, expected) = (word(12), word(20));
    let payload = &bytes[HEADER..];
    if payload.len() as u64 != announced {
        return Err(CheckpointError::Length {
            announced,
            found: payload.len() as u64,
        });
    }
    let found = checksum(word(28), payload);
    if found != expected {
        return Err(CheckpointError::Checksum { expected, found });
    }
    postcard::from_bytes(payload).map_err(CheckpointError::Decode)
}

/// The bytes of the checkpoint file at `path`, read no further than its header's magic and
/// the state's length it announces, plus one byte (so that appended bytes show).
fn read_bounded(path: &Path) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let mut f = std::fs::File::open(path)?;
    let mut bytes = Vec::new();
    (&mut f).take(HEADER as u64).read_to_end(&mut bytes)?;
    if bytes.len() < HEADER || &bytes[..8] != MAGIC {
        return Ok(bytes);
    }
    let announced = u64::from_le_bytes(bytes[12..20].try_into().expect("8 bytes"));
    f.take(announced.saturating_add(1))
        .read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// Writes a state to `path` atomically (temporary file, then rename).
pub fn save<T: Serialize>(path: &Path, state: &T) -> Result<(), CheckpointError> {
    save_labelled(path, state, 0)
}

/// Writes a state with a label in its header to `path` atomically.
pub fn save_labelled<T: Serialize>(
    path: &Path,
    state: &T,
    label: u64,
) -> Result<(), CheckpointError> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, to_bytes_labelled(state, label)?).map_err(|source| {
        CheckpointError::Io {
            what: "writing",
            path: tmp.clone(),
            source,
        }
    })?;
    std::fs::rename(&tmp, path).map_err(|source| CheckpointError::Io {
        what: "renaming to",
        path: path.to_path_buf(),
        source,
    })
}

/// The label in the header of the checkpoint at `path` (read alone, before any state).
pub fn label(path: &Path) -> Result<u64, CheckpointError> {
    use std::io::Read;
    let io = |source| CheckpointError::Io {
        what: "reading",
        path: path.to_path_buf(),
        source,
    };
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .map_err(io)?
        .take(HEADER as u64)
        .read_to_end(&mut bytes)
        .map_err(io)?;
    let in_file = |e| CheckpointError::In {
        path: path.to_path_buf(),
        source: Box::new(e),
    };
    if bytes.len() < 12 || &bytes[..8] != MAGIC {
        return Err(in_file(CheckpointError::NotACheckpoint));
    }
    let v = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if v != VERSION {
        return Err(in_file(CheckpointError::Version(v)));
    }
    if bytes.len() < HEADER {
        return Err(in_file(CheckpointError::Length {
            announced: 0,
            found: bytes.len().saturating_sub(12) as u64,
        }));
    }
    Ok(u64::from_le_bytes(
        bytes[28..36].try_into().expect("8 bytes"),
    ))
}

/// Reads a state from `path`: the header first, then no more than the state it announces (a
/// file that is not a checkpoint, such as `/dev/zero`, is refused after its first bytes).
pub fn load<T: DeserializeOwned>(path: &Path) -> Result<T, CheckpointError> {
    let bytes = read_bounded(path).map_err(|source| CheckpointError::Io {
        what: "reading",
        path: path.to_path_buf(),
        source,
    })?;
    from_bytes(&bytes).map_err(|e| CheckpointError::In {
        path: path.to_path_buf(),
        source: Box::new(e),
    })
}
