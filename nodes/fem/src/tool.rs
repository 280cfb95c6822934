//! The rigid tool (paper §3, Fig. 11): two nested shapes, an outer *repulsion shape* that pushes
//! the tissue by penalty contact on surface vertices, and an inner *cutting shape*; fine voxels
//! whose deformed centres fall inside the cutting shape are removed. A broad face spreads a force
//! over many contacts and penetrates little; an edge concentrates it, penetrates deeper, and its
//! cutting shape reaches the voxels.
//!
//! Shapes are given in the tool frame; the tool pose maps the tool frame to the world.

use nalgebra::{UnitQuaternion, Vector3};

/// A rigid pose: world = rotation · local + position.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    pub position: Vector3<f64>,
    pub rotation: UnitQuaternion<f64>,
}

impl Pose {
    pub fn identity() -> Self {
        Self {
            position: Vector3::zeros(),
            rotation: UnitQuaternion::identity(),
        }
    }
    pub fn at(position: Vector3<f64>) -> Self {
        Self {
            position,
            rotation: UnitQuaternion::identity(),
        }
    }
    pub fn to_local(&self, world: &Vector3<f64>) -> Vector3<f64> {
        self.rotation
            .inverse_transform_vector(&(world - self.position))
    }
    pub fn to_world(&self, local: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * local + self.position
    }
    /// Linear position, spherical orientation interpolation.
    pub fn lerp(&self, other: &Pose, s: f64) -> Pose {
        Pose {
            position: self.position.lerp(&other.position, s),
            rotation: self.rotation.slerp(&other.rotation, s),
        }
    }
}

/// A primitive in the tool frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// Ball of `radius` centred at `centre`.
    Sphere { centre: Vector3<f64>, radius: f64 },
    /// Segment from `a` to `b` swept by a ball of `radius`.
    Capsule {
        a: Vector3<f64>,
        b: Vector3<f64>,
        radius: f64,
    },
    /// Axis-aligned box (in the tool frame) centred at `centre`.
    Box {
        centre: Vector3<f64>,
        half: Vector3<f64>,
    },
}

impl Shape {
    /// Signed distance (negative inside) and outward unit normal at local point `p`.
    pub fn distance(&self, p: &Vector3<f64>) -> (f64, Vector3<f64>) {
        match *self {
            Shape::Sphere { centre, radius } => {
                let d = p - centre;
                let n = d.norm();
                (n - radius, if n > 1e-15 { d / n } else { Vector3::z() })
            }
            Shape::Capsule { a, b, radius } => {
                let ab = b - a;
                let t = if ab.norm_squared() > 0.0 {
                    ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let c = a + ab * t;
                let d = p - c;
                let n = d.norm();
                (n - radius, if n > 1e-15 { d / n } else { Vector3::z() })
            }
            Shape::Box { centre, half } => {
                let q = p - centre;
                let out = Vector3::new(q.x.abs() - half.x, q.y.abs() - half.y, q.z.abs() - half.z);
                let outside = Vector3::new(out.x.max(0.0), out.y.max(0.0), out.z.max(0.0));
                if outside.norm() > 0.0 {
                    let n = Vector3::new(
                        outside.x * q.x.signum(),
                        outside.y * q.y.signum(),
                        outside.z * q.z.signum(),
                    );
                    (outside.norm(), n.normalize())
                } else {
                    // inside: nearest face
                    let k = if out.x >= out.y && out.x >= out.z {
                        0
                    } else if out.y >= out.z {
                        1
                    } else {
                        2
                    };
                    let mut n = Vector3::zeros();
                    n[k] = if q[k] >= 0.0 { 1.0 } else { -1.0 };
                    (out[k], n)
                }
            }
        }
    }

    /// A box's thin axis (0, 1, 2) and the side (±1) of local point `p` across it, if `p` lies
    /// within the box's extent along the other two axes and within `margin` of the box along
    /// the thin one: where a vertex is as it comes near a blade (the side it must stay on).
    pub fn side_of(&self, p: &Vector3<f64>, margin: f64) -> Option<(usize, f64)> {
        let Shape::Box { centre, half } = *self else {
            return None;
        };
        let k = half.imin();
        let q = p - centre;
        let lateral = (0..3).all(|j| j == k || q[j].abs() <= half[j]);
        (lateral && q[k].abs() <= half[k] + margin)
            .then(|| (k, if q[k] >= 0.0 { 1.0 } else { -1.0 }))
    }

    /// Whether a point that took `side` is still beside the box: within its extent along the
    /// other two axes, and not farther than `margin` out on its own side (on the other side, or
    /// through the box, it is still beside it: that is what the side is kept for).
    pub fn beside(&self, p: &Vector3<f64>, side: (usize, f64), margin: f64) -> bool {
        let Shape::Box { centre, half } = *self else {
            return false;
        };
        let (k, s) = side;
        let q = p - centre;
        (0..3).all(|j| j == k || q[j].abs() <= half[j]) && s * q[k] <= half[k] + margin
    }

    /// [`Shape::distance`] for a point known to belong to `side` of a box's thin axis
    /// ([`Shape::side_of`]): past the mid-plane, or through the box and out of its other face,
    /// it is still pushed back out of its own face — the depth measured from that face — where
    /// the plain nearest face would push it on through a thin blade (the paper's stated
    /// limitation: a blade squeezed between the two lips of its cut). Elsewhere the same as
    /// `distance`.
    pub fn distance_on_side(&self, p: &Vector3<f64>, side: (usize, f64)) -> (f64, Vector3<f64>) {
        let plain = self.distance(p);
        let Shape::Box { centre, half } = *self else {
            return plain;
        };
        let (k, s) = side;
        let q = p - centre;
        let lateral = (0..3).all(|j| j == k || q[j].abs() <= half[j]);
        // on its own half, or laterally outside the blade: nothing to correct
        if !lateral || s * q[k] >= 0.0 {
            return plain;
        }
        let mut n = Vector3::zeros();
        n[k] = s;
        (s * q[k] - half[k], n)
    }

    /// Whether local point `p` is surely farther than `d` ≥ 0 from the shape: true only where
    /// [`Shape::distance`] is greater than `d`, from one axis (no square root); false says
    /// nothing. A box: the norm of the outside part is at least its largest component, exactly
    /// so in floating point. A ball or capsule: its axis-aligned box (the segment's, grown by
    /// the radius) is nearer than it, and a nanometre more than `d` there leaves room for the
    /// distance's own rounding.
    #[inline]
    pub fn farther_than(&self, p: &Vector3<f64>, d: f64) -> bool {
        let (lo, hi, radius) = match *self {
            Shape::Box { centre, half } => {
                let q = p - centre;
                return (0..3).any(|j| q[j].abs() - half[j] > d);
            }
            Shape::Sphere { centre, radius } => (centre, centre, radius),
            Shape::Capsule { a, b, radius } => (a.inf(&b), a.sup(&b), radius),
        };
        let d = d + radius + 1e-9;
        (0..3).any(|j| lo[j] - p[j] > d || p[j] - hi[j] > d)
    }

    /// Whether local point `p` may meet the shape or be beside it: false only where
    /// [`Shape::distance`] is positive, [`Shape::side_of`] with `margin` is `None`, and — if
    /// `sided()`, the point having taken a side — [`Shape::beside`] is false, so that the
    /// contact loop may pass over it (a box: off its extent along a broad axis, or along the
    /// thin one farther than `margin` without a side; everything near a ball or capsule).
    pub fn may_touch(&self, p: &Vector3<f64>, margin: f64, sided: impl FnOnce() -> bool) -> bool {
        let Shape::Box { centre, half } = *self else {
            return true;
        };
        let k = half.imin();
        let q = p - centre;
        if (0..3).any(|j| j != k && q[j].abs() > half[j]) {
            return false;
        }
        q[k].abs() <= half[k] + margin || sided()
    }

    /// Radius of a ball about the tool origin that contains the shape.
    /// The shape's smallest extent (m): a ball's or capsule's diameter, a box's thinnest side.
    pub fn thinnest(&self) -> f64 {
        match *self {
            Shape::Sphere { radius, .. } | Shape::Capsule { radius, .. } => 2.0 * radius,
            Shape::Box { half, .. } => 2.0 * half.min(),
        }
    }

    pub fn bound(&self) -> f64 {
        match *self {
            Shape::Sphere { centre, radius } => centre.norm() + radius,
            Shape::Capsule { a, b, radius } => a.norm().max(b.norm()) + radius,
            Shape::Box { centre, half } => centre.norm() + half.norm(),
        }
    }
}

/// Tool description (scene `[tool]` or `[[tool]]`).
#[derive(Clone, Debug, PartialEq)]
pub struct Tool {
    /// The `tool_id` of its poses, forces and contact models (one device per tool).
    pub id: u32,
    pub name: String,
    pub repulsion: Shape,
    /// `None`: a tool that only pushes.
    pub cutting: Option<Shape>,
    /// Penalty stiffness per unit contact area, Pa/m (N/m per m² of surface).
    pub contact_stiffness: f64,
    /// The contact pressure on the cutting shape's edge above which it cuts, Pa (scene
    /// `[tool] cut_pressure_pa`); `None`: it cuts wherever the tissue reaches it (the paper).
    pub cut_pressure: Option<f64>,
    /// A grasper: what it holds when closed. `None`: a tool that cannot grasp.
    pub grasp: Option<Grasp>,
    /// The device that drives it: a device profile (built-in name or file) and the ROS namespace
    /// its driver's topics resolve in.
    pub profile: String,
    pub namespace: String,
}

impl Tool {
    /// Its shapes as viewers draw them (tool frame): the repulsion shape, then the cutting
    /// shape and the grasper's jaws where it has them.
    pub fn viz_shapes(&self) -> Vec<incise_msgs::viz::ToolShape> {
        use incise_msgs::viz::ToolShape;
        let conv = |s: &Shape| match *s {
            Shape::Sphere { centre, radius } => ToolShape::Sphere {
                centre: centre.into(),
                radius,
            },
            Shape::Capsule { a, b, radius } => ToolShape::Capsule {
                a: a.into(),
                b: b.into(),
                radius,
            },
            Shape::Box { centre, half } => ToolShape::Box {
                centre: centre.into(),
                half: half.into(),
            },
        };
        std::iter::once(&self.repulsion)
            .chain(self.cutting.as_ref())
            .chain(self.grasp.as_ref().map(|g| &g.jaws))
            .map(conv)
            .collect()
    }
}

/// The jaws of a grasping tool (paper §4.1: the liver scene's second instrument). Closing the
/// grasper attaches the fine voxels whose deformed centres lie between the jaws to the tool, each
/// by a zero-length spring to where it was in the tool frame at the closing, so the tissue
/// follows the tool, is pulled and stretched; opening lets go. Held voxels that a cut separates
/// from the body stay held (the fragment stays in the grasper); held voxels that are cut away
/// are let go.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grasp {
    /// The region between the jaws, tool frame.
    pub jaws: Shape,
    /// Stiffness of the hold, N/m, shared among the held voxels (their springs in parallel).
    pub stiffness: f64,
    /// Closed while the device's gripper opening (0 closed … 1 open) is below this…
    pub close_below: f64,
    /// …or while any of these button bits is set (0: no button closes it).
    pub buttons: u32,
    /// The most voxels one closing holds (the nearest to the tool origin).
    pub max_voxels: usize,
}

impl Grasp {
    /// Whether a device state (gripper opening, buttons) closes the jaws.
    pub fn closed(&self, gripper: f64, buttons: u32) -> bool {
        (gripper.is_finite() && gripper < self.close_below) || buttons & self.buttons != 0
    }
}

impl Tool {
    /// A sphere of `radius` with a cutting ball of `cut_radius` (0 = does not cut).
    pub fn sphere(radius: f64, cut_radius: f64, contact_stiffness: f64) -> Tool {
        let c = Vector3::zeros();
        Tool {
            id: 0,
            name: "sphere".into(),
            repulsion: Shape::Sphere { centre: c, radius },
            cutting: (cut_radius > 0.0).then_some(Shape::Sphere {
                centre: c,
                radius: cut_radius,
            }),
            contact_stiffness,
            cut_pressure: None,
            grasp: None,
            profile: "generic".into(),
            namespace: "/".into(),
        }
    }
    /// A capsule along the tool's z axis.
    pub fn capsule(radius: f64, length: f64, cut_radius: f64, contact_stiffness: f64) -> Tool {
        let (a, b) = (
            Vector3::new(0.0, 0.0, -length / 2.0),
            Vector3::new(0.0, 0.0, length / 2.0),
        );
        Tool {
            id: 0,
            name: "capsule".into(),
            repulsion: Shape::Capsule { a, b, radius },
            cutting: (cut_radius > 0.0).then_some(Shape::Capsule {
                a,
                b,
                radius: cut_radius,
            }),
            contact_stiffness,
            cut_pressure: None,
            grasp: None,
            profile: "generic".into(),
            namespace: "/".into(),
        }
    }
    /// A box with an optional inner cutting box.
    pub fn boxed(
        half: Vector3<f64>,
        cut_half: Option<Vector3<f64>>,
        contact_stiffness: f64,
    ) -> Tool {
        let c = Vector3::zeros();
        Tool {
            id: 0,
            name: "box".into(),
            repulsion: Shape::Box { centre: c, half },
            cutting: cut_half.map(|h| Shape::Box { centre: c, half: h }),
            contact_stiffness,
            cut_pressure: None,
            grasp: None,
            profile: "generic".into(),
            namespace: "/".into(),
        }
    }
    /// A grasper along the tool's z axis: a shaft (capsule of `radius`, `length` above the
    /// origin) that pushes, and below it jaws of half extents `jaw_half` (a box whose top is at
    /// the origin) that hold what is between them while closed. The open jaws push nothing: they
    /// go around the tissue they will grasp.
    pub fn grasper(
        radius: f64,
        length: f64,
        jaw_half: Vector3<f64>,
        contact_stiffness: f64,
        grasp_stiffness: f64,
    ) -> Tool {
        Tool {
            id: 0,
            name: "grasper".into(),
            repulsion: Shape::Capsule {
                a: Vector3::new(0.0, 0.0, radius),
                b: Vector3::new(0.0, 0.0, radius + length),
                radius,
            },
            cutting: None,
            contact_stiffness,
            cut_pressure: None,
            grasp: Some(Grasp {
                jaws: Shape::Box {
                    centre: Vector3::new(0.0, 0.0, -jaw_half.z),
                    half: jaw_half,
                },
                stiffness: grasp_stiffness,
                close_below: 0.5,
                buttons: 1,
                max_voxels: 48,
            }),
            profile: "generic".into(),
            namespace: "/".into(),
        }
    }
    /// A blade: a thin plate (`thickness` along x, `length` along y, `height` along z) whose
    /// cutting shape is its lower edge — a capsule of `edge_radius` along y just inside the plate
    /// at z = −height/2 (paper Fig. 11b: the plate pushes, the sharp edge cuts).
    pub fn blade(
        length: f64,
        height: f64,
        thickness: f64,
        edge_radius: f64,
        contact_stiffness: f64,
    ) -> Tool {
        let z = -height / 2.0 + edge_radius;
        let hl = length / 2.0 - edge_radius;
        Tool {
            id: 0,
            name: "blade".into(),
            repulsion: Shape::Box {
                centre: Vector3::zeros(),
                half: Vector3::new(thickness / 2.0, length / 2.0, height / 2.0),
            },
            cutting: Some(Shape::Capsule {
                a: Vector3::new(0.0, -hl, z),
                b: Vector3::new(0.0, hl, z),
                radius: edge_radius,
            }),
            contact_stiffness,
            cut_pressure: None,
            grasp: None,
            profile: "generic".into(),
            namespace: "/".into(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signed_distances() {
        let s = Shape::Sphere {
            centre: Vector3::zeros(),
            radius: 1.0,
        };
        assert_eq!(s.distance(&Vector3::new(0.0, 2.0, 0.0)).0, 1.0);
        let b = Shape::Box {
            centre: Vector3::zeros(),
            half: Vector3::new(1.0, 2.0, 3.0),
        };
        let (d, n) = b.distance(&Vector3::new(0.5, 0.0, 2.9));
        assert!((d + 0.1).abs() < 1e-12 && n == Vector3::z());
        let (d, n) = b.distance(&Vector3::new(2.0, 0.0, 0.0));
        assert!((d - 1.0).abs() < 1e-12 && n == Vector3::x());
        let c = Shape::Capsule {
            a: Vector3::zeros(),
            b: Vector3::new(0.0, 0.0, 1.0),
            radius: 0.5,
        };
        assert!((c.distance(&Vector3::new(1.0, 0.0, 0.5)).0 - 0.5).abs() < 1e-12);
        assert!((c.distance(&Vector3::new(0.0, 0.0, 2.0)).0 - 0.5).abs() < 1e-12);
    }

    #[test]
    fn blade_edge_is_inside_the_plate() {
        let t = Tool::blade(0.04, 0.02, 0.002, 0.0005, 1e6);
        let Shape::Capsule { a, b, radius } = t.cutting.unwrap() else {
            panic!()
        };
        for p in [a, b] {
            for off in [
                Vector3::new(radius, 0.0, 0.0),
                Vector3::new(0.0, 0.0, -radius),
            ] {
                assert!(t.repulsion.distance(&(p + off)).0 <= 1e-12);
            }
        }
    }

    /// Where `may_touch` passes a point over, the contact loop would have done nothing with
    /// it: outside the shape, no side to take, not beside the side it has.
    #[test]
    fn what_may_touch_passes_over_touches_nothing() {
        let b = Shape::Box {
            centre: Vector3::new(0.001, -0.002, 0.0),
            half: Vector3::new(0.02, 0.003, 0.01),
        };
        let margin = 0.002;
        let mut uniform = crate::test_rng(0x9e3779b97f4a7c15u64);
        let mut rnd = move || uniform() - 0.5;
        let (mut passed, mut kept) = (0, 0);
        for _ in 0..20000 {
            let p = Vector3::new(rnd() * 0.06, rnd() * 0.03, rnd() * 0.03);
            for sided in [false, true] {
                if b.may_touch(&p, margin, || sided) {
                    kept += 1;
                    continue;
                }
                passed += 1;
                assert!(b.distance(&p).0 > 0.0, "{p:?}");
                assert!(b.side_of(&p, margin).is_none(), "{p:?}");
                if sided {
                    for s in [1.0, -1.0] {
                        assert!(!b.beside(&p, (1, s), margin), "{p:?}");
                    }
                }
            }
        }
        assert!(passed > 10000 && kept > 1000, "{passed} / {kept}");
        let ball = Shape::Sphere {
            centre: Vector3::zeros(),
            radius: 0.01,
        };
        assert!(ball.may_touch(&Vector3::new(1.0, 0.0, 0.0), margin, || false));
    }

    /// `farther_than` is true only where the distance is greater, and on most points far from
    /// a box (including those exactly one axis's `d` off it, where it must be false).
    #[test]
    fn farther_than_is_true_only_where_the_distance_is_greater() {
        let b = Shape::Box {
            centre: Vector3::new(0.001, -0.002, 0.0),
            half: Vector3::new(0.02, 0.003, 0.01),
        };
        let mut uniform = crate::test_rng(0x2545f4914f6cdd1du64);
        let mut rnd = move || uniform() - 0.5;
        let (mut far, mut said) = (0, 0);
        for i in 0..40000 {
            let mut p = Vector3::new(rnd() * 0.08, rnd() * 0.04, rnd() * 0.04);
            let d = [0.0, 0.001, 0.004][i % 3];
            if i % 7 == 0 {
                // on the boundary of the test: |q_x| − half_x = d exactly
                p.x = 0.001 + 0.02 + d;
            }
            let dist = b.distance(&p).0;
            if b.farther_than(&p, d) {
                said += 1;
                assert!(dist > d, "{p:?} {d}: {dist}");
            }
            far += (dist > d) as usize;
        }
        assert!(said > far * 9 / 10 && said > 20000, "{said} of {far}");
        let capsule = Shape::Capsule {
            a: Vector3::new(-0.018, 0.0, -0.008),
            b: Vector3::new(0.018, 0.0, -0.008),
            radius: 0.002,
        };
        let ball = Shape::Sphere {
            centre: Vector3::new(0.0, 0.01, 0.0),
            radius: 0.01,
        };
        for s in [capsule, ball] {
            let (mut far, mut said) = (0, 0);
            for i in 0..40000 {
                let p = Vector3::new(rnd() * 0.08, rnd() * 0.04, rnd() * 0.04);
                let d = [0.0, 0.001, 0.004][i % 3];
                let dist = s.distance(&p).0;
                if s.farther_than(&p, d) {
                    said += 1;
                    assert!(dist > d, "{s:?} {p:?} {d}: {dist}");
                }
                far += (dist > d) as usize;
            }
            // the box about a ball leaves out its corners
            assert!(said > far / 2 && said > 10000, "{s:?}: {said} of {far}");
        }
        assert!(!ball.farther_than(&Vector3::new(0.0, 0.025, 0.0), 0.005));
        assert!(ball.farther_than(&Vector3::new(0.0, 0.0251, 0.0), 0.005));
    }
}
