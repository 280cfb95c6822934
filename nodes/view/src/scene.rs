//! What the live view sends, as Foxglove's well-known schemas (protobuf): the surface and the
//! tools as `foxglove.SceneUpdate`, the tools' poses as `foxglove.FrameTransforms`, events as
//! `foxglove.Log`; the force and the fem's rates as JSON (plottable field by field). Pure
//! functions of the bus's payloads, so the tests check them without a server.

use foxglove::messages::{
    Color, CubePrimitive, CylinderPrimitive, FrameTransform, FrameTransforms, KeyValuePair,
    LinePrimitive, Point3, Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, Timestamp,
    TriangleListPrimitive, Vector3,
};
use incise_msgs::shm::{ContactModel, SimStats, SurfaceTriangle, ToolPose, ToolWrench};
use incise_msgs::viz::{label_color, tool_frame, ToolShape};
use std::collections::{BTreeMap, HashMap};

/// The topics of the live view (Foxglove channels).
pub mod topics {
    /// `foxglove.SceneUpdate`: entity `surface`, one triangle list per tissue label.
    pub const SURFACE: &str = "/incise/surface";
    /// `foxglove.SceneUpdate`: entity `tool_<id>` in the tool's frame.
    pub const TOOLS: &str = "/incise/tools";
    /// `foxglove.SceneUpdate`: entity `contacts_<id>`, points and penetration lines.
    pub const CONTACTS: &str = "/incise/contacts";
    /// `foxglove.FrameTransforms`: `world` → `incise_tool_<id>`.
    pub const TF: &str = "/tf";
    /// JSON [`super::ForceSample`]: the 1 kHz loop's force, decimated.
    pub const FORCE: &str = "/incise/force";
    /// JSON [`super::FemSample`]: the fem's step time, rate and model size.
    pub const FEM: &str = "/incise/fem";
    /// `foxglove.Log`: cuts, removals, fem restarts.
    pub const LOG: &str = "/incise/log";
}

/// ROS time (ns) as a foxglove timestamp.
pub fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new(
        (ns / 1_000_000_000).min(u32::MAX as u64) as u32,
        (ns % 1_000_000_000) as u32,
    )
}

fn vec3(p: [f64; 3]) -> Vector3 {
    Vector3 {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

fn point(p: [f64; 3]) -> Point3 {
    Point3 {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

fn color(c: [f64; 4]) -> Color {
    Color {
        r: c[0],
        g: c[1],
        b: c[2],
        a: c[3],
    }
}

fn pose(p: [f64; 3], q: [f64; 4]) -> Pose {
    Pose {
        position: Some(vec3(p)),
        orientation: Some(Quaternion {
            x: q[0],
            y: q[1],
            z: q[2],
            w: q[3],
        }),
    }
}

/// The colour of a tissue label (the palette of the ROS markers and the page).
pub fn tissue_color(label: u32) -> [f64; 4] {
    let c = label_color(label);
    [c.r as f64, c.g as f64, c.b as f64, c.a as f64]
}

/// The surface as one entity: a triangle list per label, its vertices shared (the fem's
/// triangle soup re-indexed: a vertex is sent once, not once per triangle). Metadata: the fem's
/// `seq`, `sim_step` and `triangles`, so a client can match it to the fem's own surface.
pub fn surface_update(
    tris: &[SurfaceTriangle],
    seq: u64,
    sim_step: u64,
    stamp_ros_ns: u64,
    frame_id: &str,
) -> SceneUpdate {
    // per label: its points, its indices, and where each vertex (by its bits) went
    type Lists = (Vec<Point3>, Vec<u32>, HashMap<[u32; 3], u32>);
    let mut by_label: BTreeMap<u32, Lists> = BTreeMap::new();
    for t in tris {
        let (points, indices, seen) = by_label.entry(t.label).or_default();
        for v in t.vertices {
            let key = v.map(f32::to_bits);
            let i = *seen.entry(key).or_insert_with(|| {
                points.push(point(v.map(|x| x as f64)));
                points.len() as u32 - 1
            });
            indices.push(i);
        }
    }
    let triangles = by_label
        .into_iter()
        .map(|(label, (points, indices, _))| TriangleListPrimitive {
            pose: Some(pose([0.0; 3], [0.0, 0.0, 0.0, 1.0])),
            points,
            color: Some(color(tissue_color(label))),
            colors: Vec::new(),
            indices,
        })
        .collect();
    let meta = |k: &str, v: String| KeyValuePair {
        key: k.into(),
        value: v,
    };
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![SceneEntity {
            timestamp: Some(timestamp(stamp_ros_ns)),
            frame_id: frame_id.into(),
            id: "surface".into(),
            metadata: vec![
                meta("seq", seq.to_string()),
                meta("sim_step", sim_step.to_string()),
                meta("triangles", tris.len().to_string()),
            ],
            triangles,
            ..Default::default()
        }],
    }
}

/// Each tool's shapes in its own frame (frame-locked: they follow `/tf`): the pushing shape grey
/// and translucent, the cutting shape and the jaws red (as the ROS markers).
pub fn tools_update(tools: &[(u32, Vec<ToolShape>)], stamp_ros_ns: u64) -> SceneUpdate {
    let entities = tools
        .iter()
        .map(|(id, shapes)| {
            let mut e = SceneEntity {
                timestamp: Some(timestamp(stamp_ros_ns)),
                frame_id: tool_frame(*id),
                id: format!("tool_{id}"),
                frame_locked: true,
                ..Default::default()
            };
            for (i, s) in shapes.iter().enumerate() {
                let c = color(if i == 0 {
                    [0.7, 0.7, 0.75, 0.6]
                } else {
                    [0.9, 0.1, 0.1, 0.9]
                });
                let id_q = [0.0, 0.0, 0.0, 1.0];
                match *s {
                    ToolShape::Sphere { centre, radius } => e.spheres.push(SpherePrimitive {
                        pose: Some(pose(centre, id_q)),
                        size: Some(vec3([2.0 * radius; 3])),
                        color: Some(c),
                    }),
                    ToolShape::Box { centre, half } => e.cubes.push(CubePrimitive {
                        pose: Some(pose(centre, id_q)),
                        size: Some(vec3(half.map(|h| 2.0 * h))),
                        color: Some(c),
                    }),
                    ToolShape::Capsule { a, b, radius } => {
                        let axis = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                        let len = (axis[0].powi(2) + axis[1].powi(2) + axis[2].powi(2)).sqrt();
                        let mid = [
                            (a[0] + b[0]) / 2.0,
                            (a[1] + b[1]) / 2.0,
                            (a[2] + b[2]) / 2.0,
                        ];
                        let d = 2.0 * radius;
                        // a cylinder's axis is its z
                        e.cylinders.push(CylinderPrimitive {
                            pose: Some(pose(mid, z_to(axis))),
                            size: Some(vec3([d, d, len])),
                            bottom_scale: 1.0,
                            top_scale: 1.0,
                            color: Some(c),
                        });
                        for end in [a, b] {
                            e.spheres.push(SpherePrimitive {
                                pose: Some(pose(end, id_q)),
                                size: Some(vec3([d; 3])),
                                color: Some(c),
                            });
                        }
                    }
                }
            }
            e
        })
        .collect();
    SceneUpdate {
        deletions: Vec::new(),
        entities,
    }
}

/// The rotation (x, y, z, w) taking +z onto `axis`.
fn z_to(axis: [f64; 3]) -> [f64; 4] {
    let n = (axis[0].powi(2) + axis[1].powi(2) + axis[2].powi(2)).sqrt();
    if !(n > 0.0) {
        return [0.0, 0.0, 0.0, 1.0];
    }
    let d = [axis[0] / n, axis[1] / n, axis[2] / n];
    if d[2] < -1.0 + 1e-12 {
        return [1.0, 0.0, 0.0, 0.0]; // half a turn about x
    }
    // q = (z × d, 1 + z·d), normalised
    let (x, y, z, w) = (-d[1], d[0], 0.0, 1.0 + d[2]);
    let m = (x * x + y * y + z * z + w * w).sqrt();
    [x / m, y / m, z / m, w / m]
}

/// `world` → each tool's frame at its newest pose.
pub fn transforms(poses: &[ToolPose], ros: impl Fn(u64) -> u64, frame_id: &str) -> FrameTransforms {
    FrameTransforms {
        transforms: poses
            .iter()
            .map(|p| FrameTransform {
                timestamp: Some(timestamp(ros(p.stamp_ns))),
                parent_frame_id: frame_id.into(),
                child_frame_id: tool_frame(p.tool_id),
                translation: Some(vec3(p.position)),
                rotation: Some(Quaternion {
                    x: p.orientation[0],
                    y: p.orientation[1],
                    z: p.orientation[2],
                    w: p.orientation[3],
                }),
            })
            .collect(),
    }
}

/// A contact model's contacts: 2 mm spheres at the points, a line along each normal as long as
/// the penetration. An empty entity out of contact, so that viewers clear it.
pub fn contacts_update(m: &ContactModel, stamp_ros_ns: u64, frame_id: &str) -> SceneUpdate {
    let mut e = SceneEntity {
        timestamp: Some(timestamp(stamp_ros_ns)),
        frame_id: frame_id.into(),
        id: format!("contacts_{}", m.tool_id),
        ..Default::default()
    };
    let mut line = LinePrimitive {
        r#type: 2, // LINE_LIST
        pose: Some(pose([0.0; 3], [0.0, 0.0, 0.0, 1.0])),
        thickness: 2.0,
        scale_invariant: true,
        color: Some(color([0.1, 0.9, 1.0, 1.0])),
        ..Default::default()
    };
    for c in m.contacts() {
        let finite = c.point.iter().chain(&c.normal).all(|x| x.is_finite()) && c.depth.is_finite();
        if !finite {
            continue;
        }
        e.spheres.push(SpherePrimitive {
            pose: Some(pose(c.point, [0.0, 0.0, 0.0, 1.0])),
            size: Some(vec3([0.002; 3])),
            color: Some(color([1.0, 0.85, 0.1, 1.0])),
        });
        let d = c.depth.max(0.0);
        line.points.push(point(c.point));
        line.points.push(point([
            c.point[0] + c.normal[0] * d,
            c.point[1] + c.normal[1] * d,
            c.point[2] + c.normal[2] * d,
        ]));
    }
    if !line.points.is_empty() {
        e.lines.push(line);
    }
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![e],
    }
}

/// One force sample (`/incise/force`): what the 1 kHz loop sent the device, N and N·m, world
/// frame; `seq` is the loop's tick, `stamp_ns` its ROS time.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ForceSample {
    pub tool_id: u32,
    pub seq: u64,
    pub pose_seq: u64,
    pub stamp_ns: u64,
    pub force: [f64; 3],
    pub torque: [f64; 3],
    /// |force|, N (the plot's line).
    pub norm: f64,
    pub flags: u32,
}

impl ForceSample {
    pub fn of(w: &ToolWrench, stamp_ros_ns: u64) -> Self {
        Self {
            tool_id: w.tool_id,
            seq: w.seq,
            pose_seq: w.pose_seq,
            stamp_ns: stamp_ros_ns,
            force: w.force,
            torque: w.torque,
            norm: (w.force[0].powi(2) + w.force[1].powi(2) + w.force[2].powi(2)).sqrt(),
            flags: w.flags,
        }
    }
}

/// The fem's state (`/incise/fem`): its step, the time it took, its rate over the last second.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FemSample {
    pub step: u64,
    pub stamp_ns: u64,
    pub step_ms: f64,
    pub fem_ms: f64,
    pub steps_per_s: f64,
    pub elements: u32,
    pub dofs: u32,
    pub triangles: u32,
    pub contacts: u32,
    pub removed_voxels: u64,
    pub severed_faces: u64,
}

impl FemSample {
    pub fn of(s: &SimStats, stamp_ros_ns: u64, steps_per_s: f64) -> Self {
        Self {
            step: s.step,
            stamp_ns: stamp_ros_ns,
            step_ms: s.step_ns as f64 * 1e-6,
            fem_ms: s.fem_ns as f64 * 1e-6,
            steps_per_s,
            elements: s.elements,
            dofs: s.dofs,
            triangles: s.triangles,
            contacts: s.contacts,
            removed_voxels: s.removed_voxels,
            severed_faces: s.severed_faces,
        }
    }
}

/// JSON Schema (draft 2020-12, what Foxglove reads for `json` channels) of the JSON topics.
pub fn json_schema(fields: &[(&str, &str)]) -> String {
    let props: serde_json::Map<String, serde_json::Value> = fields
        .iter()
        .map(|(name, ty)| {
            let v = match *ty {
                "vec3" => serde_json::json!({"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}),
                t => serde_json::json!({ "type": t }),
            };
            (name.to_string(), v)
        })
        .collect();
    serde_json::json!({"type": "object", "properties": props}).to_string()
}

/// What changed between two fem stats worth a line in the log: a cut (faces severed), a
/// removal (voxels removed), a restart (the step count going back).
pub fn events(prev: &SimStats, now: &SimStats) -> Vec<(i32, String)> {
    const INFO: i32 = 2;
    const WARNING: i32 = 3;
    let mut out = Vec::new();
    if now.step < prev.step {
        out.push((
            WARNING,
            format!(
                "fem restarted: step {} after {}; the model is back at its rest state",
                now.step, prev.step
            ),
        ));
        return out;
    }
    // summed since the last lines (the view writes them once a second)
    for (what, unit, before, after) in [
        (
            "cut",
            "faces severed",
            prev.severed_faces,
            now.severed_faces,
        ),
        ("removed", "voxels", prev.removed_voxels, now.removed_voxels),
    ] {
        if after > before {
            out.push((
                INFO,
                format!(
                    "{what}: {} {unit} by step {} ({after} in all)",
                    after - before,
                    now.step
                ),
            ));
        }
    }
    if now.elements != prev.elements {
        out.push((
            INFO,
            format!(
                "topology: {} → {} elements at step {}",
                prev.elements, now.elements, now.step
            ),
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tri(a: [f32; 3], b: [f32; 3], c: [f32; 3], label: u32) -> SurfaceTriangle {
        SurfaceTriangle {
            vertices: [a, b, c],
            label,
        }
    }

    #[test]
    fn the_surface_shares_vertices_and_keeps_every_triangle() {
        // a quad (two triangles sharing an edge) of label 1 and one triangle of label 2
        let tris = [
            tri([0., 0., 0.], [1., 0., 0.], [1., 1., 0.], 1),
            tri([0., 0., 0.], [1., 1., 0.], [0., 1., 0.], 1),
            tri([0., 0., 1.], [1., 0., 1.], [1., 1., 1.], 2),
        ];
        let u = surface_update(&tris, 7, 3, 1_500_000_000, "world");
        let e = &u.entities[0];
        assert_eq!(e.triangles.len(), 2);
        assert_eq!(e.triangles[0].points.len(), 4);
        assert_eq!(e.triangles[0].indices, [0, 1, 2, 0, 2, 3]);
        assert_eq!(e.triangles[1].indices.len(), 3);
        // every triangle's corners come back from the indexed lists
        let back: Vec<[f64; 3]> = e.triangles[0]
            .indices
            .iter()
            .map(|&i| {
                let p = &e.triangles[0].points[i as usize];
                [p.x, p.y, p.z]
            })
            .collect();
        assert_eq!(back[4], [1.0, 1.0, 0.0]);
        assert_eq!(back[5], [0.0, 1.0, 0.0]);
        let c = e.triangles[1].color.as_ref().unwrap();
        assert_eq!([c.r, c.g, c.b, c.a], tissue_color(2));
        let ts = e.timestamp.as_ref().unwrap();
        assert_eq!((ts.sec(), ts.nsec()), (1, 500_000_000));
        assert!(e
            .metadata
            .iter()
            .any(|kv| kv.key == "seq" && kv.value == "7"));
        assert!(e
            .metadata
            .iter()
            .any(|kv| kv.key == "triangles" && kv.value == "3"));
    }

    #[test]
    fn a_capsule_is_a_cylinder_along_its_axis_between_two_balls() {
        let u = tools_update(
            &[(
                1,
                vec![ToolShape::Capsule {
                    a: [0.0, 0.0, 0.0],
                    b: [0.1, 0.0, 0.0],
                    radius: 0.005,
                }],
            )],
            0,
        );
        let e = &u.entities[0];
        assert_eq!(e.frame_id, "incise_tool_1");
        assert!(e.frame_locked);
        assert_eq!(e.spheres.len(), 2);
        let cyl = &e.cylinders[0];
        let q = cyl.pose.as_ref().unwrap().orientation.as_ref().unwrap();
        // the rotation takes z onto x: rotate (0,0,1) by q
        let (x, y, z, w) = (q.x, q.y, q.z, q.w);
        let zx = 2.0 * (x * z + w * y);
        let zy = 2.0 * (y * z - w * x);
        let zz = 1.0 - 2.0 * (x * x + y * y);
        assert!((zx - 1.0).abs() < 1e-12 && zy.abs() < 1e-12 && zz.abs() < 1e-12);
        let s = cyl.size.as_ref().unwrap();
        assert!((s.z - 0.1).abs() < 1e-15 && (s.x - 0.01).abs() < 1e-15);
        assert_eq!(z_to([0.0, 0.0, -1.0]), [1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn events_name_cuts_removals_and_restarts() {
        let a = SimStats {
            step: 10,
            elements: 5,
            ..Default::default()
        };
        let b = SimStats {
            step: 11,
            severed_faces: 40,
            elements: 6,
            ..a
        };
        let e = events(&a, &b);
        assert!(
            e[0].1.starts_with("cut: 40 faces severed by step 11"),
            "{e:?}"
        );
        assert!(e[1].1.contains("5 → 6 elements"), "{e:?}");
        let r = SimStats { step: 1, ..a };
        let e = events(&b, &r);
        assert_eq!(e.len(), 1);
        assert!(e[0].1.starts_with("fem restarted"), "{e:?}");
        assert!(events(&a, &a).is_empty());
    }
}
