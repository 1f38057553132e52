//! The live frame model: what a running job sends to its watchers (DESIGN §3.3), one JSON
//! object per frame with a `type`, serialised once by serde from [`Frame`]. The service's
//! WebSocket, its relay between nodes and its Foxglove bridge all read and write frames
//! through this type.

use serde::{Deserialize, Serialize};

use super::probes::ProbeSample;
use super::summary::Event;

/// A job's status (OGC API – Processes `statusCode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    /// Queued.
    Accepted,
    /// Claimed by a worker.
    Running,
    /// Finished with results.
    Successful,
    /// Finished with an error.
    Failed,
    /// Dismissed by a client.
    Dismissed,
}

impl JobStatus {
    /// All statuses.
    pub const ALL: [JobStatus; 5] = [
        JobStatus::Accepted,
        JobStatus::Running,
        JobStatus::Successful,
        JobStatus::Failed,
        JobStatus::Dismissed,
    ];

    /// The wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Accepted => "accepted",
            JobStatus::Running => "running",
            JobStatus::Successful => "successful",
            JobStatus::Failed => "failed",
            JobStatus::Dismissed => "dismissed",
        }
    }

    /// Parses a wire name.
    pub fn parse(s: &str) -> Option<JobStatus> {
        JobStatus::ALL.into_iter().find(|x| x.as_str() == s)
    }

    /// Whether the job is over.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            JobStatus::Successful | JobStatus::Failed | JobStatus::Dismissed
        )
    }
}

/// A job's status as the live stream sends it: the statusInfo's core, and (in the first frame
/// of a connection) the rest of the statusInfo document.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StatusFrame {
    /// The job.
    #[serde(rename = "jobID")]
    pub job_id: String,
    /// Its process.
    #[serde(rename = "processID")]
    pub process_id: String,
    /// Its status.
    pub status: JobStatus,
    /// Percent done.
    pub progress: i64,
    /// What it is doing.
    pub message: String,
    /// The statusInfo's other members (times, links), when sent.
    #[serde(flatten)]
    pub info: serde_json::Map<String, serde_json::Value>,
}

/// A particle frame of the live stream: per sphere x and z (prototype m, to the
/// millimetre), radius (prototype m, to the millimetre) and speed (model m/s, three
/// significant digits), and the indices of the spheres that belong to a structure.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParticlesFrame {
    /// Prototype time (s).
    pub time_s: f64,
    /// x per sphere (prototype m).
    pub x: Vec<f32>,
    /// z per sphere (prototype m).
    pub z: Vec<f32>,
    /// Radius per sphere (prototype m).
    pub r: Vec<f32>,
    /// Speed per sphere (model m/s).
    pub speed: Vec<f32>,
    /// Indices of the spheres that are members of a structure.
    pub structure: Vec<u32>,
}

/// `x` rounded to the millimetre.
fn millimetre(x: f64) -> f32 {
    ((x * 1000.0).round() / 1000.0) as f32
}

/// `v` rounded to three significant digits.
fn three_digits(v: f64) -> f32 {
    if v == 0.0 || !v.is_finite() {
        return v as f32;
    }
    let e = 10f64.powi(v.abs().log10().floor() as i32 - 2);
    ((v / e).round() * e) as f32
}

impl ParticlesFrame {
    /// The frame of a particle snapshot.
    pub fn of(p: &super::sink::Particles) -> Self {
        ParticlesFrame {
            time_s: p.time_s,
            x: p.pos.iter().map(|q| millimetre(q[0])).collect(),
            z: p.pos.iter().map(|q| millimetre(q[2])).collect(),
            r: p.radius.iter().map(|&r| millimetre(r)).collect(),
            speed: p.speed.iter().map(|&v| three_digits(v)).collect(),
            structure: (0..p.structure.len() as u32)
                .filter(|&k| p.structure[k as usize])
                .collect(),
        }
    }
}

/// One frame of the live stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Frame {
    /// The job's status.
    Status(StatusFrame),
    /// A probe sample.
    Probe(ProbeSample),
    /// An event of the run.
    Event(Event),
    /// A particle frame.
    Particles(ParticlesFrame),
    /// The first structure's pose and box (one per probe sample).
    Structure(super::sink::StructurePose),
    /// A vertical section of the pore water (with each particle frame).
    Fluid(super::sink::FluidSection),
    /// The subscriber fell behind and missed frames.
    Lagged {
        /// How many.
        missed: u64,
    },
}

/// Which kind a frame is, without its contents.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameKind {
    /// [`Frame::Status`].
    Status,
    /// [`Frame::Probe`].
    Probe,
    /// [`Frame::Event`].
    Event,
    /// [`Frame::Particles`].
    Particles,
    /// [`Frame::Structure`].
    Structure,
    /// [`Frame::Fluid`].
    Fluid,
    /// [`Frame::Lagged`].
    Lagged,
}

impl Frame {
    /// Its kind.
    pub fn kind(&self) -> FrameKind {
        match self {
            Frame::Status(_) => FrameKind::Status,
            Frame::Probe(_) => FrameKind::Probe,
            Frame::Event(_) => FrameKind::Event,
            Frame::Particles(_) => FrameKind::Particles,
            Frame::Structure(_) => FrameKind::Structure,
            Frame::Fluid(_) => FrameKind::Fluid,
            Frame::Lagged { .. } => FrameKind::Lagged,
        }
    }

    /// Whether this is a job's final status (the last frame of its feed).
    pub fn is_final_status(&self) -> bool {
        matches!(self, Frame::Status(s) if s.status.is_final())
    }

    /// The frame's prototype time (s), where it has one.
    pub fn time_s(&self) -> Option<f64> {
        match self {
            Frame::Probe(p) => Some(p.time_s),
            Frame::Event(e) => Some(e.time_s),
            Frame::Particles(p) => Some(p.time_s),
            Frame::Structure(s) => Some(s.time_s),
            Frame::Fluid(f) => Some(f.time_s),
            Frame::Status(_) | Frame::Lagged { .. } => None,
        }
    }

    /// The frame as JSON text.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a frame always serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::stage::Stage;

    #[test]
    fn frames_carry_their_type_and_read_back() {
        let p = Frame::Probe(ProbeSample::new(Stage::Rise, 2.5));
        let text = p.to_json();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["type"], "probe");
        assert_eq!(v["stage"], "rise");
        assert_eq!(serde_json::from_str::<Frame>(&text).unwrap(), p);
        // values that are not finite travel as null and come back as NaN
        let mut q = ProbeSample::new(Stage::Seepage, 1.0);
        q.downstream_level_m = f64::NAN;
        q.uplift_profile_kpa = vec![1.0, f64::NAN];
        let text = Frame::Probe(q).to_json();
        assert!(text.contains("\"downstream_level_m\":null"), "{text}");
        let Frame::Probe(back) = serde_json::from_str::<Frame>(&text).unwrap() else {
            panic!("a probe frame")
        };
        assert!(back.downstream_level_m.is_nan() && back.uplift_profile_kpa[1].is_nan());
        assert_eq!(back.uplift_profile_kpa[0], 1.0);
        let l = Frame::Lagged { missed: 7 }.to_json();
        assert_eq!(l, r#"{"type":"lagged","missed":7}"#);
        let s = Frame::Status(StatusFrame {
            job_id: "j".into(),
            process_id: "levee-failure".into(),
            status: JobStatus::Failed,
            progress: 40,
            message: "m".into(),
            info: serde_json::Map::new(),
        });
        let back: Frame = serde_json::from_str(&s.to_json()).unwrap();
        assert!(back.is_final_status());
    }

    #[test]
    fn particle_values_are_rounded_for_the_wire() {
        assert_eq!(millimetre(1.23456), 1.235);
        assert_eq!(three_digits(0.00123456), 0.00123);
        assert_eq!(three_digits(-98765.0), -98800.0);
        assert_eq!(three_digits(0.0), 0.0);
        let text = serde_json::to_string(&millimetre(12.3456)).unwrap();
        assert_eq!(text, "12.346");
    }
}
