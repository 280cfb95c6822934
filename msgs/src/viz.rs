//! What viewers show of a session, as standard ROS messages: the deformed surface, the tool's
//! shapes and the contacts as visualization_msgs markers (what RViz and Foxglove both display),
//! one palette per tissue label. The bridge publishes them on ROS 2, the recorder writes them
//! into bags, the live view draws the same shapes and colours.

use crate::ros::{
    ColorRGBA, Header, Marker, MarkerArray, Pose, Quaternion, Time, Vector3 as RosVector3,
};
use crate::shm::{ContactModel, SurfaceTriangle};
use nalgebra::{UnitQuaternion, Vector3};

/// The ROS topics of what viewers show (the bridge publishes them live, the recorder writes
/// them into bags): the surface (`visualization_msgs/Marker`), each tool's shapes and the
/// contacts (`visualization_msgs/MarkerArray`).
pub const SURFACE_TOPIC: &str = "/incise/viz/surface";
pub const TOOL_TOPIC: &str = "/incise/viz/tool";
pub const CONTACTS_TOPIC: &str = "/incise/viz/contacts";

/// The tf frame of tool `id` (its shapes are drawn in it; `world` → it on `/tf`).
pub fn tool_frame(id: u32) -> String {
    format!("incise_tool_{id}")
}

/// A tool shape in the tool's frame (m), as the scene defines it.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ToolShape {
    Sphere {
        centre: [f64; 3],
        radius: f64,
    },
    Capsule {
        a: [f64; 3],
        b: [f64; 3],
        radius: f64,
    },
    Box {
        centre: [f64; 3],
        half: [f64; 3],
    },
}

/// Tissue colours by label (label 0 is never on the surface): skin-, fat-, muscle-like tones,
/// then a repeating palette.
pub fn label_color(label: u32) -> ColorRGBA {
    const PALETTE: [[f32; 3]; 6] = [
        [0.91, 0.70, 0.60],
        [0.98, 0.87, 0.55],
        [0.75, 0.25, 0.25],
        [0.55, 0.65, 0.85],
        [0.60, 0.80, 0.55],
        [0.80, 0.60, 0.85],
    ];
    let c = PALETTE[(label.max(1) as usize - 1) % PALETTE.len()];
    ColorRGBA {
        r: c[0],
        g: c[1],
        b: c[2],
        a: 1.0,
    }
}

fn header(stamp_ns: i64, frame_id: &str) -> Header {
    Header {
        stamp: Time::from_ns(stamp_ns),
        frame_id: frame_id.into(),
    }
}

fn v(p: [f64; 3]) -> RosVector3 {
    RosVector3 {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

/// The surface as one TRIANGLE_LIST marker: 3 points per triangle, a colour per vertex (what
/// RViz and Foxglove both take), every `k`-th triangle when there are more than `max`.
pub fn surface_marker(
    tris: &[SurfaceTriangle],
    stamp_ns: i64,
    frame_id: &str,
    max: usize,
) -> Marker {
    let stride = tris.len().div_ceil(max.max(1)).max(1);
    let mut m = Marker::new(
        header(stamp_ns, frame_id),
        "incise/surface",
        0,
        Marker::TRIANGLE_LIST,
    );
    let n = tris.len().div_ceil(stride);
    m.points.reserve(3 * n);
    m.colors.reserve(3 * n);
    for t in tris.iter().step_by(stride) {
        let c = label_color(t.label);
        for p in t.vertices {
            m.points.push(v([p[0] as f64, p[1] as f64, p[2] as f64]));
            m.colors.push(c);
        }
    }
    m
}

/// One marker per tool shape, in the tool's frame: the pushing shape grey and translucent, the
/// cutting shape red.
pub fn tool_markers(shapes: &[ToolShape], tool_id: u32, stamp_ns: i64) -> MarkerArray {
    let frame = tool_frame(tool_id);
    let mut markers = Vec::new();
    for (i, s) in shapes.iter().enumerate() {
        let color = if i == 0 {
            ColorRGBA {
                r: 0.7,
                g: 0.7,
                b: 0.75,
                a: 0.6,
            }
        } else {
            ColorRGBA {
                r: 0.9,
                g: 0.1,
                b: 0.1,
                a: 0.9,
            }
        };
        let mut m = |ty: i32, centre: [f64; 3], q: UnitQuaternion<f64>, scale: [f64; 3]| {
            let id = markers.len() as i32;
            let mut m = Marker::new(header(stamp_ns, &frame), "incise/tool", id, ty);
            m.frame_locked = true;
            m.pose = Pose {
                position: v(centre),
                orientation: Quaternion {
                    x: q.i,
                    y: q.j,
                    z: q.k,
                    w: q.w,
                },
            };
            m.scale = v(scale);
            m.color = color;
            markers.push(m);
        };
        let id = UnitQuaternion::identity();
        match *s {
            ToolShape::Sphere { centre, radius } => {
                m(Marker::SPHERE, centre, id, [2.0 * radius; 3])
            }
            ToolShape::Box { centre, half } => m(
                Marker::CUBE,
                centre,
                id,
                [2.0 * half[0], 2.0 * half[1], 2.0 * half[2]],
            ),
            ToolShape::Capsule { a, b, radius } => {
                let (a, b) = (Vector3::from(a), Vector3::from(b));
                let axis = b - a;
                // a cylinder marker's axis is its z
                let q =
                    UnitQuaternion::rotation_between(&Vector3::z(), &axis).unwrap_or_else(|| {
                        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
                    });
                let mid = (a + b) / 2.0;
                let d = 2.0 * radius;
                m(Marker::CYLINDER, mid.into(), q, [d, d, axis.norm()]);
                m(Marker::SPHERE, a.into(), id, [d; 3]);
                m(Marker::SPHERE, b.into(), id, [d; 3]);
            }
        }
    }
    MarkerArray { markers }
}

/// The contacts of a contact model, world frame: the points (SPHERE_LIST, 2 mm) and each
/// penetration as a line along its normal (LINE_LIST, length = depth). Empty lists when out of
/// contact, so that viewers clear them.
pub fn contact_markers(m: &ContactModel, stamp_ns: i64, frame_id: &str) -> MarkerArray {
    let mut points = Marker::new(
        header(stamp_ns, frame_id),
        "incise/contacts",
        0,
        Marker::SPHERE_LIST,
    );
    points.scale = v([0.002; 3]);
    points.color = ColorRGBA {
        r: 1.0,
        g: 0.85,
        b: 0.1,
        a: 1.0,
    };
    let mut lines = Marker::new(
        header(stamp_ns, frame_id),
        "incise/contacts",
        1,
        Marker::LINE_LIST,
    );
    lines.scale = v([0.0005, 0.0, 0.0]); // line width
    lines.color = ColorRGBA {
        r: 0.1,
        g: 0.9,
        b: 1.0,
        a: 1.0,
    };
    let n = (m.n_contacts as usize).min(m.contacts.len());
    for c in &m.contacts[..n] {
        let p = Vector3::from(c.point);
        let nrm = Vector3::from(c.normal);
        if !(p.iter().all(|x| x.is_finite()) && nrm.iter().all(|x| x.is_finite())) {
            continue;
        }
        points.points.push(v(c.point));
        lines.points.push(v(c.point));
        lines.points.push(v((p + nrm * c.depth.max(0.0)).into()));
    }
    MarkerArray {
        markers: vec![points, lines],
    }
}
