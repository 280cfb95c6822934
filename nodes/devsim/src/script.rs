//! Where a virtual device is at time t.

use incise_fem::tool::Pose;
use incise_fem::toolpath::ToolPath;
use incise_fem::Scene;
use nalgebra::Vector3;

/// The scene's body (the world box of its labelled voxels) and its tool's repulsion margin (m):
/// where a scripted device path goes.
pub fn body_box(scene: &Scene) -> (Vector3<f64>, Vector3<f64>, f64) {
    let v = &scene.volume;
    let (mut lo, mut hi) = (
        Vector3::repeat(f64::INFINITY),
        Vector3::repeat(f64::NEG_INFINITY),
    );
    for (i, &l) in v.labels.iter().enumerate() {
        if l != 0 {
            let w = v.frame.to_world(&v.voxel_centre(v.coords(i)));
            lo = lo.inf(&w);
            hi = hi.sup(&w);
        }
    }
    let margin = scene.tool().map(|t| t.repulsion.bound()).unwrap_or(0.01);
    (lo, hi, margin)
}

/// The benchmark's scripted cut: the tool comes down over the centre of the body at 2 cm/s to
/// 30 % of its height below the top, then sweeps back and forth along x over half the width at
/// 2 cm/s, pressing and cutting all the while.
pub fn scripted_cut(lo: Vector3<f64>, hi: Vector3<f64>, margin: f64, t: f64) -> Pose {
    let v = 0.02;
    let c = (lo + hi) * 0.5;
    let start = hi.z + margin;
    let bottom = hi.z - 0.3 * (hi.z - lo.z);
    let descend = (start - bottom) / v;
    if t <= descend {
        return Pose::at(Vector3::new(c.x, c.y, start - v * t));
    }
    let half = 0.25 * (hi.x - lo.x);
    // triangle wave in x around the centre
    let s = v * (t - descend);
    let period = 4.0 * half;
    let ph = s % period;
    let x = if ph < half {
        ph
    } else if ph < 3.0 * half {
        2.0 * half - ph
    } else {
        ph - period
    };
    Pose::at(Vector3::new(c.x + x, c.y, bottom))
}

/// Where the device is at time t: a tool path, the scripted cut, or the default press — down
/// over the body's centre from `margin` above its top at `speed`, then hold `depth` below the
/// top.
pub struct Script {
    path: Option<ToolPath>,
    /// The scripted cut through the body's box (lo, hi).
    cut: Option<(Vector3<f64>, Vector3<f64>)>,
    centre: Vector3<f64>,
    top: f64,
    margin: f64,
    speed: f64,
    depth: f64,
}

impl Script {
    /// The default press (`cut` false) or the scripted cut over a scene's body.
    /// The default press or the scripted cut over the body of the scene named `scene` (a file,
    /// a built-in name, a NIfTI volume): `incise devsim`'s script.
    pub fn for_scene_named(
        scene: &str,
        cut: bool,
        speed: f64,
        depth: f64,
    ) -> Result<Self, incise_fem::SceneError> {
        let scene = incise_fem::scene::open(scene, None)?;
        Ok(Self::for_scene(&scene, cut, speed, depth))
    }

    pub fn for_scene(scene: &Scene, cut: bool, speed: f64, depth: f64) -> Self {
        let (lo, hi, margin) = body_box(scene);
        Script {
            path: None,
            cut: cut.then_some((lo, hi)),
            centre: (lo + hi) * 0.5,
            top: hi.z,
            margin,
            speed,
            depth,
        }
    }

    /// Follow a tool path instead.
    pub fn with_path(mut self, path: ToolPath) -> Self {
        self.path = Some(path);
        self
    }

    /// The gripper opening at time t: the tool path's, else open.
    pub fn gripper(&self, t: f64) -> f64 {
        self.path.as_ref().map_or(1.0, |p| p.gripper_at(t))
    }

    pub fn at(&self, t: f64) -> Pose {
        if let Some((lo, hi)) = self.cut {
            return scripted_cut(lo, hi, self.margin, t);
        }
        match &self.path {
            Some(p) => p.at(t),
            None => Pose::at(Vector3::new(
                self.centre.x,
                self.centre.y,
                (self.top + self.margin - self.speed * t).max(self.top - self.depth),
            )),
        }
    }
}
