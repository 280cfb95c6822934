//! Checkpoints: the whole state of a tissue in a file, so that a fem node that dies (a crash, a
//! kill -9, a machine that froze) comes back where it was, its cuts in place, instead of at the
//! scene's rest state.
//!
//! What is stored is what the scene cannot rebuild: every cut in order (the branched grid is
//! rebuilt by replaying them through the same code the session ran, so the node numbering — and
//! with it every per-node array — comes out the same), the sides of the cut sheets, and the
//! positions, velocities and element rotations (as the bits of each f64: a resumed body is the
//! body, not a rounding of it). The scene itself is named by the caller's `setup` string (the fem
//! node's configuration); a checkpoint is resumed only onto a tissue built from the same one.
//! The file is JSON, written whole or not at all (a temporary beside it, synced, renamed).

use crate::tissue::Tissue;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use std::path::{Path, PathBuf};

const FORMAT: u32 = 1;

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Checkpoint {
    pub format: u32,
    /// The configuration the tissue was built from (the fem node's).
    pub setup: String,
    /// The fem's step count.
    pub steps: u64,
    /// Each cut as (voxels removed, faces severed).
    pub cuts: Vec<(Vec<u32>, Vec<u64>)>,
    /// The side each voxel near a cut sheet took, and the sheets started.
    pub sides: Vec<(u32, u32)>,
    pub sheets: u32,
    /// What the replayed grid must have: nodes, elements, surface triangles.
    pub nodes: usize,
    pub elements: usize,
    pub triangles: usize,
    /// Positions, velocities (grid frame) and element rotations (w, i, j, k), as f64 bits.
    pub x: Vec<[u64; 3]>,
    pub v: Vec<[u64; 3]>,
    pub rotations: Vec<[u64; 4]>,
}

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("checkpoint {path}: not a checkpoint: {why}")]
    Parse { path: PathBuf, why: String },
    #[error("checkpoint {path}: {why}")]
    Mismatch { path: PathBuf, why: String },
}

fn bits3(v: &Vector3<f64>) -> [u64; 3] {
    [v.x.to_bits(), v.y.to_bits(), v.z.to_bits()]
}

fn vec3(b: &[u64; 3]) -> Vector3<f64> {
    Vector3::new(
        f64::from_bits(b[0]),
        f64::from_bits(b[1]),
        f64::from_bits(b[2]),
    )
}

impl Tissue {
    /// The tissue's state as a checkpoint of a tissue built from `setup`.
    pub fn checkpoint(&self, setup: &str) -> Checkpoint {
        let mut sides: Vec<(u32, u32)> = self.sides.iter().map(|(&g, &s)| (g, s)).collect();
        sides.sort_unstable();
        Checkpoint {
            format: FORMAT,
            setup: setup.to_string(),
            steps: self.sim.steps,
            cuts: self
                .cut_log
                .iter()
                .map(|c| (c.voxels.clone(), c.faces.clone()))
                .collect(),
            sides,
            sheets: self.sheets,
            nodes: self.sim.grid.nodes(),
            elements: self.sim.grid.elements.len(),
            triangles: self.surface.triangle_count(),
            x: self.sim.x.iter().map(bits3).collect(),
            v: self.sim.v.iter().map(bits3).collect(),
            rotations: self
                .sim
                .rotations()
                .iter()
                .map(|q| {
                    let c = q.quaternion().coords; // (i, j, k, w)
                    [c.w.to_bits(), c.x.to_bits(), c.y.to_bits(), c.z.to_bits()]
                })
                .collect(),
        }
    }

    /// Resume a tissue just built from the checkpoint's `setup` (no step taken, nothing cut):
    /// its cuts replayed, then its state. `path` names the file in errors. On an error the
    /// tissue may be partly cut: build it again.
    pub fn resume(&mut self, c: &Checkpoint, path: &Path) -> Result<(), CheckpointError> {
        let bad = |why: String| CheckpointError::Mismatch {
            path: path.to_path_buf(),
            why,
        };
        if c.format != FORMAT {
            return Err(bad(format!(
                "format {} (this build reads format {FORMAT})",
                c.format
            )));
        }
        if self.sim.steps != 0 || !self.cut_log.is_empty() {
            return Err(bad(
                "the tissue to resume has already stepped or been cut".into()
            ));
        }
        let voxels = self.sim.grid.voxel_element.len();
        let mut cuts = Vec::with_capacity(c.cuts.len());
        for (k, (vox, faces)) in c.cuts.iter().enumerate() {
            if vox.iter().any(|&g| g as usize >= voxels)
                || faces.iter().any(|&f| (f / 3) as usize >= voxels)
            {
                return Err(bad(format!(
                    "cut {k} names a voxel outside the scene's {voxels}"
                )));
            }
            cuts.push(crate::cut::Cut {
                voxels: vox.clone(),
                faces: faces.clone(),
            });
        }
        self.replay_cuts(&cuts);
        let (nodes, elements) = (self.sim.grid.nodes(), self.sim.grid.elements.len());
        let tris = self.surface.triangle_count();
        if (nodes, elements, tris) != (c.nodes, c.elements, c.triangles)
            || c.x.len() != nodes
            || c.v.len() != nodes
            || c.rotations.len() != elements
        {
            return Err(bad(format!(
                "its cuts give {nodes} nodes, {elements} elements and {tris} triangles on this scene; \
                 it holds {} nodes, {} elements and {} triangles (another scene or another build?)",
                c.nodes, c.elements, c.triangles
            )));
        }
        let x: Vec<Vector3<f64>> = c.x.iter().map(vec3).collect();
        let v: Vec<Vector3<f64>> = c.v.iter().map(vec3).collect();
        if !x.iter().chain(&v).all(|p| p.iter().all(|c| c.is_finite())) {
            return Err(bad("it holds a non-finite position or velocity".into()));
        }
        let rotations = c
            .rotations
            .iter()
            .map(|q| {
                let q = Quaternion::new(
                    f64::from_bits(q[0]),
                    f64::from_bits(q[1]),
                    f64::from_bits(q[2]),
                    f64::from_bits(q[3]),
                );
                UnitQuaternion::new_unchecked(q)
            })
            .collect();
        self.sim.set_state(x, v, rotations, c.steps);
        self.sides = c.sides.iter().copied().collect();
        self.sheets = c.sheets;
        self.refresh_after_resume();
        Ok(())
    }
}

/// Write `c` to `path` whole or not at all (a temporary file renamed over it), and durably
/// (synced to disk, its directory too) before returning.
pub fn write(path: &Path, c: &Checkpoint) -> Result<(), CheckpointError> {
    write_as(path, c, true)
}

/// [`write`]; `durable` false skips the syncs: the file is still whole or absent for a process
/// that dies at any point (the rename is atomic, the page cache outlives the process), only a
/// machine that loses power may lose it. The fem node syncs at most once a second: a cutting
/// fem offers a checkpoint every 50 ms, and a sync each time would keep the disk busy for the
/// whole machine (a recorder, other sessions) to save at most a second of a cut.
pub fn write_as(path: &Path, c: &Checkpoint, durable: bool) -> Result<(), CheckpointError> {
    let io = |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    };
    let bytes = serde_json::to_vec(c).map_err(|e| io(std::io::Error::other(e)))?;
    let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
    let r = (|| {
        use std::io::Write;
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&bytes)?;
        if durable {
            f.sync_all()?;
        }
        std::fs::rename(&tmp, path)?;
        if let Some(dir) = path
            .parent()
            .filter(|d| !d.as_os_str().is_empty() && durable)
        {
            std::fs::File::open(dir)?.sync_all()?;
        }
        Ok(())
    })();
    if r.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    r.map_err(io)
}

/// Read a checkpoint (`Ok(None)`: there is none at `path`).
pub fn read(path: &Path) -> Result<Option<Checkpoint>, CheckpointError> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => {
            return Err(CheckpointError::Io {
                path: path.to_path_buf(),
                source,
            })
        }
    };
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|e| CheckpointError::Parse {
            path: path.to_path_buf(),
            why: e.to_string(),
        })
}
