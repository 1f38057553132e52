//! Bounded reads of the files a command is given: a file larger than its kind can be (a
//! device such as `/dev/zero`, a wrong path, a damaged size) is refused after the bound, never
//! read into memory whole.

use std::io::Read;
use std::path::Path;

/// The largest scenario document (bytes): a listed deposit of the most grains a server takes
/// (2 million spheres of about 100 bytes of JSON each) fits.
pub const MAX_SCENARIO_BYTES: u64 = 256 << 20;

/// The largest text table or run file read whole (probe tables, FEWS run and series files,
/// summaries).
pub const MAX_TABLE_BYTES: u64 = 1 << 30;

/// The largest trajectory `levee inspect` and `levee recover` read into memory.
pub const MAX_TRAJECTORY_BYTES: u64 = 8 << 30;

/// Why a file was not read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file could not be opened or read.
    #[error("reading {}", path.display())]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file holds more than its kind may.
    #[error("{path}: more than {limit} bytes, larger than a {what} can be (is it the right file?)")]
    TooLarge {
        /// The file.
        path: std::path::PathBuf,
        /// The bound (bytes).
        limit: u64,
        /// The kind of file expected.
        what: &'static str,
    },
    /// The path names a device (such as `/dev/zero`), not a file.
    #[error("{path} is a device, not a {what} file")]
    Device {
        /// The path.
        path: std::path::PathBuf,
        /// The kind of file expected.
        what: &'static str,
    },
    /// The file is not UTF-8 text.
    #[error("{}: not UTF-8 text", path.display())]
    NotText {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: std::string::FromUtf8Error,
    },
}

/// The bytes of `path`, refused once more than `limit` have been read (`what` names the kind
/// of file in the message). A regular file larger than the limit is refused by its size, before
/// any of it is read; a device is refused outright (a pipe is read up to the limit).
pub fn read_limited(path: &Path, limit: u64, what: &'static str) -> Result<Vec<u8>, ReadError> {
    use std::os::unix::fs::FileTypeExt;
    let io = |source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    };
    let f = std::fs::File::open(path).map_err(io)?;
    let meta = f.metadata().map_err(io)?;
    let ty = meta.file_type();
    if ty.is_char_device() || ty.is_block_device() {
        return Err(ReadError::Device {
            path: path.to_path_buf(),
            what,
        });
    }
    if ty.is_file() && meta.len() > limit {
        return Err(ReadError::TooLarge {
            path: path.to_path_buf(),
            limit,
            what,
        });
    }
    let mut bytes = Vec::new();
    f.take(limit.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(io)?;
    if bytes.len() as u64 > limit {
        return Err(ReadError::TooLarge {
            path: path.to_path_buf(),
            limit,
            what,
        });
    }
    Ok(bytes)
}

/// The text of `path`, as [`read_limited`].
pub fn read_text_limited(path: &Path, limit: u64, what: &'static str) -> Result<String, ReadError> {
    String::from_utf8(read_limited(path, limit, what)?).map_err(|source| ReadError::NotText {
        path: path.to_path_buf(),
        source,
    })
}
