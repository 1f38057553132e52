//! `trajectory.mcap` (DESIGN §3.1): the probes and events as JSON on `/probes`, `/events` and
//! `/log`, and in Foxglove's well-known protobuf schemas the grains (`/particles`,
//! foxglove.PointCloud), the structure's pose (`/tf`, foxglove.FrameTransform) and box
//! (`/structure`, foxglove.SceneUpdate, once) and a section of the fluid (`/fluid`,
//! foxglove.Grid); the scenario as submitted, the scaling table and the build as metadata.
//!
//! The file is written to `trajectory.mcap.partial` and renamed to `trajectory.mcap` when
//! finished, so a finished name always means a finished file.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use foxglove::Encode;
use foxglove::messages::packed_element_field::NumericType;
use foxglove::messages::{
    Color, CubePrimitive, FrameTransform, Grid, PackedElementField, PointCloud, Pose, Quaternion,
    SceneEntity, SceneUpdate, Timestamp, Vector2, Vector3 as V,
};

use crate::run::error::OutputError;
use crate::run::sink::{FluidSection, FrameSink, Particles, Record, StructurePose};
use crate::run::summary::Event;
use crate::scenario::Scenario;

/// Particle positions and radii in a frame are rounded to at most this fraction of the
/// smallest grain's radius (see [`frame_quantum`]).
const PARTICLE_QUANTUM: f64 = 50.0;

/// The step (prototype m) to which a particle frame rounds positions and radii: the largest
/// power of two not above 1/50 of the smallest grain's radius `r_min` (prototype m). A power
/// of two, so that every rounded value has zeros in its low float32 mantissa bits, which the
/// chunk compressor removes: an arbitrary step such as `r_min / 50` itself leaves a rounded
/// value's mantissa full (a multiple of 1.7 mm is not short in binary): el-shamy's frames take
/// 13.2 instead of 11.4 bytes a grain with it (docs/benchmarks.md). `None` where there is no
/// grain.
pub fn frame_quantum(r_min: f64) -> Option<f64> {
    (r_min.is_finite() && r_min > 0.0).then(|| (r_min / PARTICLE_QUANTUM).log2().floor().exp2())
}

/// zstd level of the trajectory's chunks. Level 19 would shrink the particle frames further,
/// but the mcap crate's indexed chunk reader (`Summary::stream_chunk`) then returns only part
/// of a chunk's messages, so the default stays.
pub const ZSTD_LEVEL: u32 = 3;

/// The probe message schema (JSON Schema), also kept in `api/schemas/probe.schema.json`.
pub const PROBE_SCHEMA: &str = include_str!("../../../api/schemas/probe.schema.json");

/// The event message schema.
pub const EVENT_SCHEMA: &str = include_str!("../../../api/schemas/event.schema.json");

/// Probe samples between two ends of a chunk (a killed run keeps what came before).
const FLUSH_EVERY: u64 = 64;

/// MCAP log time of a prototype time (s): nanoseconds from the Unix epoch, so that a viewer's
/// timeline reads in prototype seconds from 1970-01-01T00:00:00Z.
pub fn log_time(t_s: f64) -> u64 {
    (t_s.max(0.0) * 1e9) as u64
}

/// The protobuf timestamp of a prototype time (s).
fn timestamp(t_s: f64) -> Timestamp {
    let ns = log_time(t_s);
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

fn float_field(name: &str, i: u32) -> PackedElementField {
    PackedElementField {
        name: name.into(),
        offset: 4 * i,
        r#type: NumericType::Float32 as i32,
    }
}

fn encode(msg: &impl Encode) -> Result<Vec<u8>, OutputError> {
    let mut buf = Vec::new();
    msg.encode(&mut buf)
        .map_err(|e| OutputError::Encode(e.to_string()))?;
    Ok(buf)
}

/// A `foxglove.PointCloud` (protobuf) in the `world` frame from packed little-endian float32
/// points of x, y, z, radius and speed (20 bytes each): the trajectory's `/particles` message.
pub fn point_cloud(t_s: f64, data: Vec<u8>) -> Result<Vec<u8>, OutputError> {
    encode(&PointCloud {
        timestamp: Some(timestamp(t_s)),
        frame_id: "world".into(),
        pose: None,
        point_stride: 20,
        fields: vec![
            float_field("x", 0),
            float_field("y", 1),
            float_field("z", 2),
            float_field("radius", 3),
            float_field("speed", 4),
        ],
        data: data.into(),
    })
}

/// A particle frame: one point per grain (x, y, z, radius in prototype m, speed in m/s as
/// float32), in the `world` frame; the structures' member spheres are left out. Positions
/// and radii are rounded to a power of two near 1/50 of the smallest grain's radius, and
/// speeds to 10 mantissa bits (3 significant digits): the dropped bits are noise to a viewer,
/// and zeros compress.
fn encode_particles(p: &Particles) -> Result<Vec<u8>, OutputError> {
    let grains = || (0..p.pos.len()).filter(|&k| !p.structure[k]);
    let r_min = grains().map(|k| p.radius[k]).fold(f64::INFINITY, f64::min);
    let q = frame_quantum(r_min);
    let round = |x: f64| q.map_or(x, |q| (x / q).round() * q);
    let mut data = Vec::with_capacity(p.pos.len() * 20);
    for k in grains() {
        let [x, y, z] = p.pos[k];
        for v in [x, y, z, p.radius[k]] {
            data.extend_from_slice(&(round(v) as f32).to_le_bytes());
        }
        let speed = f32::from_bits((p.speed[k] as f32).to_bits() & 0xFFFF_E000);
        data.extend_from_slice(&speed.to_le_bytes());
    }
    point_cloud(p.time_s, data)
}

/// The fluid section as a foxglove.Grid in the `world` frame: the grid's x–y plane turned
/// onto the world's x–z plane, float32 fields per cell.
pub(crate) fn encode_fluid(f: &FluidSection) -> Result<Vec<u8>, OutputError> {
    let mut data = Vec::with_capacity(f.values.len() * 16);
    for v in &f.values {
        for x in v {
            data.extend_from_slice(&x.to_le_bytes());
        }
    }
    let h = std::f64::consts::FRAC_1_SQRT_2;
    encode(&Grid {
        timestamp: Some(timestamp(f.time_s)),
        frame_id: "world".into(),
        // +90° about x
        pose: Some(Pose {
            position: Some(V {
                x: f.origin[0],
                y: f.origin[1],
                z: f.origin[2],
            }),
            orientation: Some(Quaternion {
                x: h,
                y: 0.0,
                z: 0.0,
                w: h,
            }),
        }),
        column_count: f.columns as u32,
        cell_size: Some(Vector2 {
            x: f.cell[0],
            y: f.cell[1],
        }),
        row_stride: (f.columns * 16) as u32,
        cell_stride: 16,
        fields: vec![
            float_field("pore_pressure_kpa", 0),
            float_field("head_m", 1),
            float_field("porosity", 2),
            float_field("velocity_m_s", 3),
        ],
        data: data.into(),
    })
}

fn vector(v: nalgebra::Vector3<f64>) -> V {
    V {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

/// The structure's pose (`world` → `structure`).
pub(crate) fn encode_pose(s: &StructurePose) -> Result<Vec<u8>, OutputError> {
    let [x, y, z, w] = s.rotation;
    encode(&FrameTransform {
        timestamp: Some(timestamp(s.time_s)),
        parent_frame_id: "world".into(),
        child_frame_id: "structure".into(),
        translation: Some(vector(s.translation)),
        rotation: Some(Quaternion { x, y, z, w }),
    })
}

/// The structure's box in its own frame.
pub(crate) fn encode_scene(s: &StructurePose) -> Result<Vec<u8>, OutputError> {
    encode(&SceneUpdate {
        deletions: vec![],
        entities: vec![SceneEntity {
            timestamp: Some(timestamp(s.time_s)),
            frame_id: "structure".into(),
            id: "structure".into(),
            frame_locked: true,
            cubes: vec![CubePrimitive {
                pose: Some(Pose {
                    position: Some(vector(s.box_centre)),
                    orientation: Some(Quaternion {
                        x: 0.0,
                        y: 0.0,
                        z: 0.0,
                        w: 1.0,
                    }),
                }),
                size: Some(vector(s.box_size)),
                color: Some(Color {
                    r: 0.6,
                    g: 0.6,
                    b: 0.65,
                    a: 0.8,
                }),
            }],
            ..Default::default()
        }],
    })
}

/// A file that refuses every write and seek once its fence is up: an abandoned run drops its
/// trajectory writer (which finishes the file on drop, and whose buffer flushes on drop)
/// without a byte more reaching the disk, and the file handle and buffers are freed.
struct Fenced {
    file: File,
    fence: Arc<AtomicBool>,
}

impl Fenced {
    fn check(&self) -> std::io::Result<()> {
        if self.fence.load(Ordering::SeqCst) {
            Err(std::io::Error::other(
                "the run was abandoned: no more output",
            ))
        } else {
            Ok(())
        }
    }
}

impl Write for Fenced {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.check()?;
        self.file.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.check()?;
        self.file.flush()
    }
}

impl std::io::Seek for Fenced {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.check()?;
        self.file.seek(pos)
    }
}

/// What the trajectory records besides the scenario: the build's facts.
#[derive(Clone, Debug)]
pub struct BuildInfo {
    /// Worker threads.
    pub threads: usize,
}

/// The particle frames, poses, scene updates and log lines, up to log time `cutoff`, of the
/// trajectory of the run that wrote checkpoint `ck` (in `RUN/checkpoints/`): the newer of
/// `RUN/trajectory.mcap` and the `.partial` one of a run that was killed. Whatever cannot be
/// read is skipped.
pub fn earlier_frames(ck: &Path, cutoff: u64) -> Vec<(String, u64, Vec<u8>)> {
    let Some(run_dir) = ck.parent().and_then(|p| p.parent()) else {
        return Vec::new();
    };
    // the newer of the finished and the partial file
    let file = ["trajectory.mcap.partial", "trajectory.mcap"]
        .iter()
        .map(|n| run_dir.join(n))
        .filter_map(|p| Some((std::fs::metadata(&p).ok()?.modified().ok()?, p)))
        .max_by_key(|(t, _)| *t)
        .map(|(_, p)| p);
    let Some(bytes) = file.and_then(|f| std::fs::read(f).ok()) else {
        return Vec::new();
    };
    messages(&bytes, true)
        .map_while(|m| m.ok())
        .filter(|m| {
            matches!(
                m.channel.topic.as_str(),
                "/particles" | "/tf" | "/structure" | "/log" | "/fluid"
            ) && m.log_time <= cutoff
        })
        .map(|m| (m.channel.topic.clone(), m.log_time, m.data.into_owned()))
        .collect()
}

/// The largest record (and decompressed chunk) [`messages`] reads: far above what the writer
/// makes, far below what a damaged length field asks for.
pub const MAX_RECORD_BYTES: usize = 1 << 30;

/// The messages of an MCAP file in memory, in file order, read with every length bounded
/// ([`MAX_RECORD_BYTES`]) and each chunk's checksum checked before its records are used, so
/// that a damaged file ends the stream with an error instead of an allocation of the size a
/// flipped bit announces (the `mcap` crate's `MessageStream` sets no such bound). With
/// `ignore_end_magic` the stream ends at the data end record (a file without its footer).
pub fn messages(bytes: &[u8], ignore_end_magic: bool) -> Messages<'_> {
    let opts = mcap::sans_io::LinearReaderOptions::default()
        .with_record_length_limit(MAX_RECORD_BYTES)
        .with_prevalidate_chunk_crcs(true)
        .with_skip_end_magic(ignore_end_magic);
    Messages {
        reader: mcap::sans_io::MessageReader::new_with_options(opts),
        bytes,
        at: 0,
    }
}

/// The iterator of [`messages`].
pub struct Messages<'a> {
    reader: mcap::sans_io::MessageReader,
    bytes: &'a [u8],
    at: usize,
}

impl Iterator for Messages<'_> {
    type Item = mcap::McapResult<mcap::Message<'static>>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            match self.reader.next_event()? {
                Err(e) => return Some(Err(e)),
                Ok(mcap::sans_io::MessageReadEvent::Message(m)) => return Some(Ok(m)),
                Ok(mcap::sans_io::MessageReadEvent::ReadRequest(n)) => {
                    let n = n.min(self.bytes.len() - self.at);
                    let buf = self.reader.insert(n);
                    buf.copy_from_slice(&self.bytes[self.at..self.at + n]);
                    self.reader.notify_read(n);
                    self.at += n;
                }
            }
        }
    }
}

/// The channels of the trajectory.
struct Channels {
    probes: u16,
    events: u16,
    log: u16,
    particles: u16,
    pose: u16,
    scene: u16,
    fluid: u16,
}

/// The trajectory of a run folder, written as records come.
pub struct Trajectory {
    mcap: Option<mcap::Writer<BufWriter<Fenced>>>,
    /// Raised by [`FrameSink::abandon`]: the file takes no more bytes.
    fence: Arc<AtomicBool>,
    ch: Channels,
    seq: u32,
    samples: u64,
    scene_sent: bool,
    dir: PathBuf,
}

impl Trajectory {
    /// Creates `dir/trajectory.mcap.partial` with its schemas, channels and metadata
    /// (`submitted`: the scenario document as submitted), and copies into it the frames of
    /// an earlier part of the run (`earlier`, from [`earlier_frames`]).
    pub fn create(
        dir: &Path,
        s: &Scenario,
        submitted: &[u8],
        build: &BuildInfo,
        earlier: Vec<(String, u64, Vec<u8>)>,
    ) -> Result<Self, OutputError> {
        let path = dir.join("trajectory.mcap.partial");
        let fence = Arc::new(AtomicBool::new(false));
        let file = File::create(&path).map_err(OutputError::io(&path))?;
        let f = BufWriter::new(Fenced {
            file,
            fence: fence.clone(),
        });
        let err = OutputError::mcap;
        let mut mcap = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(ZSTD_LEVEL)
            .create(f)
            .map_err(err(&path))?;
        let ch = Self::channels(&mut mcap).map_err(err(&path))?;
        Self::metadata(&mut mcap, s, submitted, build).map_err(err(&path))?;
        let mut t = Trajectory {
            mcap: Some(mcap),
            fence,
            ch,
            seq: 0,
            samples: 0,
            scene_sent: false,
            dir: dir.to_path_buf(),
        };
        for (topic, time, data) in earlier {
            let channel = match topic.as_str() {
                "/particles" => t.ch.particles,
                "/tf" => t.ch.pose,
                "/log" => t.ch.log,
                "/fluid" => t.ch.fluid,
                _ => {
                    t.scene_sent = true;
                    t.ch.scene
                }
            };
            t.message(channel, time, &data)?;
        }
        Ok(t)
    }

    fn channels<W: Write + std::io::Seek>(
        mcap: &mut mcap::Writer<W>,
    ) -> Result<Channels, mcap::McapError> {
        let none = BTreeMap::new();
        let schema = mcap.add_schema("levee.Probe", "jsonschema", PROBE_SCHEMA.as_bytes())?;
        let probes = mcap.add_channel(schema, "/probes", "json", &none)?;
        let es = mcap.add_schema("levee.Event", "jsonschema", EVENT_SCHEMA.as_bytes())?;
        let events = mcap.add_channel(es, "/events", "json", &none)?;
        let log = mcap.add_channel(es, "/log", "json", &none)?;
        let mut proto = |schema: Option<foxglove::Schema>, topic: &str| {
            let sc = schema.expect("well-known schemas have one");
            let id = mcap.add_schema(&sc.name, &sc.encoding, &sc.data)?;
            mcap.add_channel(id, topic, "protobuf", &none)
        };
        Ok(Channels {
            probes,
            events,
            log,
            particles: proto(PointCloud::get_schema(), "/particles")?,
            pose: proto(FrameTransform::get_schema(), "/tf")?,
            scene: proto(SceneUpdate::get_schema(), "/structure")?,
            fluid: proto(Grid::get_schema(), "/fluid")?,
        })
    }

    /// The scenario as submitted, the scaling table and the build.
    fn metadata<W: Write + std::io::Seek>(
        mcap: &mut mcap::Writer<W>,
        s: &Scenario,
        submitted: &[u8],
        build: &BuildInfo,
    ) -> Result<(), mcap::McapError> {
        let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
        mcap.write_metadata(&mcap::records::Metadata {
            name: "scenario".into(),
            metadata: BTreeMap::from([("json".to_string(), text(submitted))]),
        })?;
        mcap.write_metadata(&mcap::records::Metadata {
            name: "scaling".into(),
            metadata: s
                .scaling
                .table()
                .into_iter()
                .map(|f| {
                    (
                        f.quantity.to_string(),
                        format!("{}", f.model_over_prototype),
                    )
                })
                .chain([("g_level".to_string(), format!("{}", s.scaling.n))])
                .collect(),
        })?;
        let facts = [
            ("levee_version", env!("CARGO_PKG_VERSION").to_string()),
            ("threads", build.threads.to_string()),
            ("seed", s.spec.seed.to_string()),
            ("dem_dt_s", format!("{}", s.dem_dt_s)),
            ("fluid_dt_s", format!("{}", s.fluid_dt_s())),
            ("fluid_substeps", s.spec.dem.fluid_substeps.to_string()),
        ];
        mcap.write_metadata(&mcap::records::Metadata {
            name: "build".into(),
            metadata: facts.map(|(k, v)| (k.to_string(), v)).into(),
        })?;
        mcap.attach(&mcap::Attachment {
            log_time: 0,
            create_time: 0,
            name: "scenario.json".into(),
            media_type: "application/json".into(),
            data: Cow::Borrowed(submitted),
        })
    }

    fn path(&self) -> PathBuf {
        self.dir.join("trajectory.mcap.partial")
    }

    fn message(&mut self, channel: u16, t: u64, data: &[u8]) -> Result<(), OutputError> {
        let path = self.path();
        let mcap = self.mcap.as_mut().ok_or(OutputError::WriterStopped)?;
        mcap.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: channel,
                sequence: self.seq,
                log_time: t,
                publish_time: t,
            },
            data,
        )
        .map_err(OutputError::mcap(path))?;
        self.seq += 1;
        Ok(())
    }

    fn json(
        &mut self,
        channel: u16,
        t_s: f64,
        v: &impl serde::Serialize,
    ) -> Result<(), OutputError> {
        let data = serde_json::to_vec(v).map_err(|e| OutputError::Encode(e.to_string()))?;
        self.message(channel, log_time(t_s), &data)
    }

    /// Ends the current chunk (a killed run keeps what came before).
    fn flush(&mut self) -> Result<(), OutputError> {
        let path = self.path();
        let mcap = self.mcap.as_mut().ok_or(OutputError::WriterStopped)?;
        mcap.flush().map_err(OutputError::mcap(path))
    }
}

/// A log line on `/log`: an event of kind `log` with its message.
#[derive(serde::Serialize)]
struct LogLine<'a> {
    #[serde(flatten)]
    event: Event,
    message: &'a str,
}

impl FrameSink for Trajectory {
    fn write(&mut self, r: &Record) -> Result<(), OutputError> {
        match r {
            Record::Probe(p) => {
                self.json(self.ch.probes, p.time_s, p)?;
                self.samples += 1;
                if self.samples.is_multiple_of(FLUSH_EVERY) {
                    self.flush()?;
                }
                Ok(())
            }
            Record::Event(e) => self.json(self.ch.events, e.time_s, e),
            Record::Log { time_s, text } => {
                let line = LogLine {
                    event: Event {
                        kind: "log".into(),
                        time_s: *time_s,
                        head_m: None,
                    },
                    message: text,
                };
                self.json(self.ch.log, *time_s, &line)
            }
            Record::Particles(p) => {
                let d = encode_particles(p)?;
                self.message(self.ch.particles, log_time(p.time_s), &d)
            }
            Record::Structure(s) => {
                let d = encode_pose(s)?;
                self.message(self.ch.pose, log_time(s.time_s), &d)?;
                if !self.scene_sent {
                    self.scene_sent = true;
                    let d = encode_scene(s)?;
                    self.message(self.ch.scene, log_time(s.time_s), &d)?;
                }
                Ok(())
            }
            Record::Fluid(f) => {
                let d = encode_fluid(f)?;
                self.message(self.ch.fluid, log_time(f.time_s), &d)
            }
            Record::Flush => self.flush(),
        }
    }

    fn finish(&mut self) -> Result<(), OutputError> {
        let path = self.path();
        let mut mcap = self.mcap.take().ok_or(OutputError::WriterStopped)?;
        mcap.finish().map_err(OutputError::mcap(&path))?;
        drop(mcap);
        let done = self.dir.join("trajectory.mcap");
        std::fs::rename(&path, &done).map_err(OutputError::io(done))
    }

    /// Lets go of the file without writing what is buffered: the file is fenced before its
    /// writer is dropped (the writer's attempt to finish the file then fails at its first
    /// write).
    fn abandon(&mut self) {
        self.fence.store(true, Ordering::SeqCst);
        drop(self.mcap.take());
    }
}
