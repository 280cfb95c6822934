//! Scripted tool trajectories: timed poses in a small text format.
//!
//! ```text
//! # t [s], x, y, z [m] (world frame), optionally qx, qy, qz, qw (tool → world rotation),
//! # optionally last the gripper opening (0 closed … 1 open; a grasper closes below its
//! # `close_below`)
//! 0.0,  0.05, 0.04, 0.12
//! 1.0,  0.05, 0.04, 0.08, 0, 0, 0, 1
//! 1.5,  0.05, 0.04, 0.08, 0
//! ```
//! One pose per line, commas or spaces between numbers, `#` starts a comment. Times strictly
//! increase. Between rows the position is interpolated linearly and the rotation by slerp; before
//! the first row the first pose holds, after the last row the last.

use crate::tool::Pose;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use std::path::{Path, PathBuf};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum PathError {
    #[error("{path}: cannot read: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}:{line}: {why}")]
    Line {
        path: PathBuf,
        line: usize,
        why: String,
    },
    #[error("{path}: no poses (one line per pose: t, x, y, z[, qx, qy, qz, qw][, gripper])")]
    Empty { path: PathBuf },
}

enum Segment {
    Before,
    Between(usize, f64),
    After,
}

/// A timed pose sequence.
#[derive(Clone, Debug, PartialEq)]
pub struct ToolPath {
    pub samples: Vec<(f64, Pose)>,
    /// The gripper opening of each sample (1, open, where a line gives none).
    pub gripper: Vec<f64>,
}

impl ToolPath {
    pub fn read(path: &Path) -> Result<Self, PathError> {
        let text = incise_msgs::limits::read_text(path).map_err(|source| PathError::Io {
            path: path.into(),
            source,
        })?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self, PathError> {
        let mut samples: Vec<(f64, Pose)> = Vec::new();
        let mut gripper = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let err = |why: String| PathError::Line {
                path: path.into(),
                line: i + 1,
                why,
            };
            let nums: Vec<f64> = line
                .split(|c: char| c == ',' || c.is_whitespace())
                .filter(|s| !s.is_empty())
                .map(|s| s.parse::<f64>().map_err(|e| err(format!("`{s}`: {e}"))))
                .collect::<Result<_, _>>()?;
            if !(4..=9).contains(&nums.len()) || nums.len() == 6 || nums.len() == 7 {
                return Err(err(format!(
                    "{} numbers; expected 4 (t, x, y, z) or 8 (t, x, y, z, qx, qy, qz, qw), each optionally followed by the gripper opening",
                    nums.len()
                )));
            }
            let grip = if nums.len() == 5 || nums.len() == 9 {
                let g = nums[nums.len() - 1];
                if !(0.0..=1.0).contains(&g) {
                    return Err(err(format!(
                        "gripper opening {g}: expected 0 (closed) to 1 (open)"
                    )));
                }
                g
            } else {
                1.0
            };
            if let Some(bad) = nums.iter().find(|v| !v.is_finite()) {
                return Err(err(format!("{bad} is not a finite number")));
            }
            let t = nums[0];
            if let Some((last, _)) = samples.last() {
                if t <= *last {
                    return Err(err(format!(
                        "time {t} s does not increase (previous {last} s)"
                    )));
                }
            }
            let rotation = if nums.len() >= 8 {
                let q = Quaternion::new(nums[7], nums[4], nums[5], nums[6]);
                if (q.norm() - 1.0).abs() > 1e-3 {
                    return Err(err(format!("quaternion norm {:.6} is not 1", q.norm())));
                }
                UnitQuaternion::from_quaternion(q)
            } else {
                UnitQuaternion::identity()
            };
            samples.push((
                t,
                Pose {
                    position: Vector3::new(nums[1], nums[2], nums[3]),
                    rotation,
                },
            ));
            gripper.push(grip);
        }
        if samples.is_empty() {
            return Err(PathError::Empty { path: path.into() });
        }
        Ok(Self { samples, gripper })
    }

    /// The gripper opening at time t (linear between rows, held outside them).
    pub fn gripper_at(&self, t: f64) -> f64 {
        match self.segment(t) {
            Segment::Before => self.gripper[0],
            Segment::Between(i, f) => self.gripper[i] + (self.gripper[i + 1] - self.gripper[i]) * f,
            Segment::After => self.gripper[self.gripper.len() - 1],
        }
    }

    /// Where `t` falls: before the first row, between rows `i` and `i + 1` at fraction `f`, or
    /// after the last (a binary search: a long path costs log n per sample).
    fn segment(&self, t: f64) -> Segment {
        let s = &self.samples;
        if t <= s[0].0 {
            return Segment::Before;
        }
        // the first row at or after t
        let j = s.partition_point(|(ts, _)| *ts < t);
        if j >= s.len() {
            return Segment::After;
        }
        let (a, b) = (s[j - 1].0, s[j].0);
        Segment::Between(j - 1, (t - a) / (b - a))
    }

    /// The pose at time t.
    pub fn at(&self, t: f64) -> Pose {
        let s = &self.samples;
        match self.segment(t) {
            Segment::Before => s[0].1,
            Segment::Between(i, f) => s[i].1.lerp(&s[i + 1].1, f),
            Segment::After => s[s.len() - 1].1,
        }
    }

    pub fn duration(&self) -> f64 {
        self.samples.last().unwrap().0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_interpolates() {
        let p = ToolPath::parse(
            "# a press\n0, 0, 0, 1\n1.0 0 0 0 0 0 0.7071067811865476 0.7071067811865476\n",
            Path::new("p.csv"),
        )
        .unwrap();
        let mid = p.at(0.5);
        assert!((mid.position.z - 0.5).abs() < 1e-12);
        assert!((mid.rotation.angle() - std::f64::consts::FRAC_PI_4).abs() < 1e-9);
        assert_eq!(p.at(-1.0), p.samples[0].1);
        assert_eq!(p.at(9.0), p.samples[1].1);
        assert_eq!(p.gripper_at(0.5), 1.0);
        let g = ToolPath::parse("0, 0, 0, 1, 1\n1, 0, 0, 1, 0\n", Path::new("g.csv")).unwrap();
        assert!((g.gripper_at(0.25) - 0.75).abs() < 1e-12 && g.gripper_at(2.0) == 0.0);
    }

    #[test]
    fn errors_name_file_and_line() {
        for (text, expect) in [
            ("0,0,0,0\n0,1,1,1\n", "p.csv:2: time 0 s does not increase"),
            ("0,0,0\n", "p.csv:1: 3 numbers"),
            ("0,0,0,x\n", "p.csv:1: `x`"),
            ("0,0,0,NaN\n", "p.csv:1: NaN is not a finite"),
            ("0,0,0,0,1,1,0,0\n", "quaternion norm"),
            ("0,0,0,0,1,1\n", "6 numbers"),
            ("0,0,0,0,2\n", "gripper opening 2"),
            ("# nothing\n", "no poses"),
        ] {
            let e = ToolPath::parse(text, Path::new("p.csv"))
                .unwrap_err()
                .to_string();
            assert!(e.contains(expect), "`{e}` should contain `{expect}`");
        }
    }
}
