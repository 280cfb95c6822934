//! Offscreen rendering of the deformed surface and the tool to an image (`incise render`):
//! flat-shaded triangles, 4× multisampled, sRGB, on any adapter.

use crate::{Gpu, GpuError};
use incise_fem::tool::{Pose, Shape};
use nalgebra::{Matrix4, Point3, Vector3};
use std::path::Path;

/// One triangle to draw: world positions (m) and a linear RGB colour with a shininess weight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Triangle {
    pub p: [Vector3<f64>; 3],
    pub color: [f32; 4],
}

/// A pinhole camera, ROS conventions (z up).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub eye: Vector3<f64>,
    pub target: Vector3<f64>,
    pub up: Vector3<f64>,
    /// Vertical field of view, degrees.
    pub fov_y: f64,
    pub near: f64,
    pub far: f64,
}

impl Camera {
    /// A camera that sees the box [lo, hi] whole from `azimuth` (degrees from +x about +z) and
    /// `elevation` (degrees above the x–y plane).
    pub fn framing(lo: Vector3<f64>, hi: Vector3<f64>, azimuth: f64, elevation: f64) -> Camera {
        let target = (lo + hi) * 0.5;
        let radius = ((hi - lo).norm() * 0.5).max(1e-6);
        let fov_y: f64 = 30.0;
        let (a, e) = (azimuth.to_radians(), elevation.to_radians());
        let dir = Vector3::new(e.cos() * a.cos(), e.cos() * a.sin(), e.sin());
        let dist = radius / (fov_y.to_radians() * 0.5).sin() * 1.02;
        let up = if e.cos().abs() < 1e-3 {
            Vector3::y()
        } else {
            Vector3::z()
        };
        Camera {
            eye: target + dir * dist,
            target,
            up,
            fov_y,
            near: (dist - radius * 1.5).max(dist * 0.01),
            far: dist + radius * 1.5,
        }
    }

    /// Clip-space transform (wgpu's depth range 0..1).
    pub fn view_proj(&self, aspect: f64) -> Matrix4<f64> {
        let view = Matrix4::look_at_rh(
            &Point3::from(self.eye),
            &Point3::from(self.target),
            &self.up,
        );
        let f = 1.0 / (self.fov_y.to_radians() * 0.5).tan();
        let (n, fa) = (self.near, self.far);
        #[rustfmt::skip]
        let proj = Matrix4::new(
            f / aspect, 0.0, 0.0, 0.0,
            0.0, f, 0.0, 0.0,
            0.0, 0.0, fa / (n - fa), n * fa / (n - fa),
            0.0, 0.0, -1.0, 0.0,
        );
        proj * view
    }
}

/// An RGBA8 (sRGB) image.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<u8>,
}

impl Image {
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 4] {
        let i = 4 * (x + self.width * y) as usize;
        [
            self.rgba[i],
            self.rgba[i + 1],
            self.rgba[i + 2],
            self.rgba[i + 3],
        ]
    }

    pub fn save_png(&self, path: &Path) -> Result<(), GpuError> {
        let err = |e: String| GpuError::Other(format!("{}: {e}", path.display()));
        // whole or not at all
        incise_msgs::output::write_whole(path, &[], |out| {
            let mut enc = png::Encoder::new(out, self.width, self.height);
            enc.set_color(png::ColorType::Rgba);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
            let mut w = enc.write_header().map_err(std::io::Error::other)?;
            w.write_image_data(&self.rgba)
                .map_err(std::io::Error::other)?;
            w.finish().map_err(std::io::Error::other)
        })
        .map_err(|e| err(e.to_string()))
    }
}

/// Linear RGB of a tissue label, with a wet-tissue shininess (label 0: grey).
pub fn label_color(label: u32) -> [f32; 4] {
    const PALETTE: [[f32; 3]; 6] = [
        [0.62, 0.20, 0.20], // flesh
        [0.80, 0.66, 0.42], // fat / white matter: cream
        [0.35, 0.06, 0.06], // liver / vessel: dark red
        [0.75, 0.40, 0.30], // pink
        [0.50, 0.50, 0.22], // yellow-green
        [0.30, 0.30, 0.55], // blue-grey
    ];
    if label == 0 {
        return [0.5, 0.5, 0.5, 0.3];
    }
    let c = PALETTE[(label as usize - 1) % PALETTE.len()];
    [c[0], c[1], c[2], 0.35]
}

/// The tool's colour: steel.
pub const TOOL_COLOR: [f32; 4] = [0.55, 0.58, 0.62, 0.8];

/// Triangles of a tool shape at `pose` (spheres and capsules as latitude–longitude meshes).
pub fn shape_triangles(shape: &Shape, pose: &Pose, color: [f32; 4]) -> Vec<Triangle> {
    let mut out = Vec::new();
    let mut quad = |a: Vector3<f64>, b: Vector3<f64>, c: Vector3<f64>, d: Vector3<f64>| {
        let (a, b, c, d) = (
            pose.to_world(&a),
            pose.to_world(&b),
            pose.to_world(&c),
            pose.to_world(&d),
        );
        out.push(Triangle {
            p: [a, b, c],
            color,
        });
        out.push(Triangle {
            p: [a, c, d],
            color,
        });
    };
    match *shape {
        Shape::Box { centre, half } => {
            let (p, t) = incise_fem::collide::box_mesh(centre - half, centre + half, 0);
            for t in t {
                let w = t.map(|v| pose.to_world(&p[v as usize]));
                out.push(Triangle { p: w, color });
            }
        }
        Shape::Sphere { centre, radius } => swept_ball(centre, centre, radius, &mut quad),
        Shape::Capsule { a, b, radius } => swept_ball(a, b, radius, &mut quad),
    }
    out
}

/// A ball of `radius` swept from a to b: two hemispheres joined by a cylinder.
fn swept_ball(
    a: Vector3<f64>,
    b: Vector3<f64>,
    radius: f64,
    quad: &mut impl FnMut(Vector3<f64>, Vector3<f64>, Vector3<f64>, Vector3<f64>),
) {
    let axis = if (b - a).norm() > 1e-12 {
        (b - a).normalize()
    } else {
        Vector3::z()
    };
    let t = if axis.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = axis.cross(&t).normalize();
    let v = axis.cross(&u);
    let (n_lat, n_lon) = (12, 24);
    // latitude φ from −π/2 (a's pole) to π/2 (b's pole); the a half is around a, the b half around b
    let point = |i: usize, j: usize| {
        let phi = -std::f64::consts::FRAC_PI_2 + std::f64::consts::PI * i as f64 / n_lat as f64;
        let th = 2.0 * std::f64::consts::PI * j as f64 / n_lon as f64;
        let c = if i <= n_lat / 2 { a } else { b };
        c + (u * th.cos() + v * th.sin()) * (radius * phi.cos()) + axis * (radius * phi.sin())
    };
    for i in 0..n_lat {
        for j in 0..n_lon {
            quad(
                point(i, j),
                point(i, j + 1),
                point(i + 1, j + 1),
                point(i + 1, j),
            );
        }
        if i == n_lat / 2 - 1 {
            // the cylinder between the hemispheres
            for j in 0..n_lon {
                let (p0, p1) = (point(i + 1, j), point(i + 1, j + 1));
                quad(p0, p1, p1 + (b - a), p0 + (b - a));
            }
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Vertex {
    position: [f32; 3],
    normal: [f32; 3],
    color: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ViewUniform {
    view_proj: [[f32; 4]; 4],
    eye: [f32; 4],
    key_light: [f32; 4],
    fill_light: [f32; 4],
}

const FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
const DEPTH: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
const SAMPLES: u32 = 4;

/// The render pipeline on one device.
pub struct Renderer {
    gpu: Gpu,
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
}

impl Renderer {
    pub fn new(gpu: &Gpu) -> Renderer {
        let device = &gpu.device;
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("render.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("render.wgsl").into()),
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("view"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }],
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("render"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let attrs = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x4];
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("surface"),
            layout: Some(&pl),
            vertex: wgpu::VertexState {
                module: &module,
                entry_point: Some("vs"),
                compilation_options: Default::default(),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: std::mem::size_of::<Vertex>() as u64,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &attrs,
                })],
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: Default::default(),
                bias: Default::default(),
            }),
            multisample: wgpu::MultisampleState {
                count: SAMPLES,
                ..Default::default()
            },
            fragment: Some(wgpu::FragmentState {
                module: &module,
                entry_point: Some("fs"),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format: FORMAT,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });
        Renderer {
            gpu: gpu.clone(),
            pipeline,
            layout,
        }
    }

    pub fn adapter(&self) -> &str {
        &self.gpu.name
    }

    /// Draw the triangles seen by `camera` into a `width` × `height` image.
    pub fn draw(
        &self,
        triangles: &[Triangle],
        camera: &Camera,
        width: u32,
        height: u32,
        background: [f64; 3],
    ) -> Result<Image, GpuError> {
        let max = self.gpu.device.limits().max_texture_dimension_2d;
        if width == 0 || height == 0 || width > max || height > max {
            return Err(GpuError::Other(format!(
                "image {width}×{height}: expected 1 to {max} pixels a side"
            )));
        }
        let device = &self.gpu.device;
        let queue = &self.gpu.queue;
        let verts = vertices(triangles);
        let vbuf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("triangles"),
            size: (std::mem::size_of_val(verts.as_slice()) as u64).max(64),
            usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        queue.write_buffer(&vbuf, 0, bytemuck::cast_slice(&verts));
        let (_ubuf, bind) = self.view(camera, width as f64 / height as f64);
        let size = wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: 1,
        };
        let texture = |label, format, samples, usage| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size,
                mip_level_count: 1,
                sample_count: samples,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let msaa = texture(
            "msaa",
            FORMAT,
            SAMPLES,
            wgpu::TextureUsages::RENDER_ATTACHMENT,
        );
        let resolved = texture(
            "image",
            FORMAT,
            1,
            wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
        );
        let depth = texture(
            "depth",
            DEPTH,
            SAMPLES,
            wgpu::TextureUsages::RENDER_ATTACHMENT,
        );
        let (msaa_v, resolved_v, depth_v) = (
            msaa.create_view(&Default::default()),
            resolved.create_view(&Default::default()),
            depth.create_view(&Default::default()),
        );
        let row = (4 * width).next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT);
        let out = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: row as u64 * height as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = device.create_command_encoder(&Default::default());
        {
            // the background is given in sRGB; the target is linear
            let lin = |c: f64| c.clamp(0.0, 1.0).powf(2.2);
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("surface"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &msaa_v,
                    depth_slice: None,
                    resolve_target: Some(&resolved_v),
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color {
                            r: lin(background[0]),
                            g: lin(background[1]),
                            b: lin(background[2]),
                            a: 1.0,
                        }),
                        store: wgpu::StoreOp::Discard,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &depth_v,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.set_vertex_buffer(0, vbuf.slice(..));
            pass.draw(0..verts.len() as u32, 0..1);
        }
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &resolved,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &out,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(row),
                    rows_per_image: Some(height),
                },
            },
            size,
        );
        queue.submit([enc.finish()]);
        let rgba = self.read_back(&out, row, width, height)?;
        Ok(Image {
            width,
            height,
            rgba,
        })
    }

    /// The view's uniform (projection, eye, lights) and its bind group.
    fn view(&self, camera: &Camera, aspect: f64) -> (wgpu::Buffer, wgpu::BindGroup) {
        let (device, queue) = (&self.gpu.device, &self.gpu.queue);
        let vp = camera.view_proj(aspect).cast::<f32>();
        let fwd = (camera.target - camera.eye).normalize();
        let right = fwd.cross(&camera.up).normalize();
        // key light over the viewer's right shoulder, fill from the left below
        let key = -fwd + camera.up * 0.8 + right * 0.5;
        let fill = -fwd - camera.up * 0.3 - right * 0.8;
        let f4 = |v: Vector3<f64>| [v.x as f32, v.y as f32, v.z as f32, 0.0];
        let uniform = ViewUniform {
            view_proj: vp.into(),
            eye: f4(camera.eye),
            key_light: f4(key),
            fill_light: f4(fill),
        };
        let ubuf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("view"),
            size: std::mem::size_of::<ViewUniform>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        queue.write_buffer(&ubuf, 0, bytemuck::bytes_of(&uniform));
        let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("view"),
            layout: &self.layout,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: ubuf.as_entire_binding(),
            }],
        });
        (ubuf, bind)
    }

    /// Map the read-back buffer and take the image's rows out of it (rows are padded to
    /// wgpu's copy alignment).
    fn read_back(
        &self,
        out: &wgpu::Buffer,
        row: u32,
        width: u32,
        height: u32,
    ) -> Result<Vec<u8>, GpuError> {
        let device = &self.gpu.device;
        let slice = out.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError::Other(format!("{}: {e}", self.gpu.name)))?;
        rx.recv()
            .map_err(|e| GpuError::Other(e.to_string()))?
            .map_err(|e| GpuError::Other(format!("{}: reading the image: {e}", self.gpu.name)))?;
        let data = slice
            .get_mapped_range()
            .map_err(|e| GpuError::Other(format!("{}: reading the image: {e}", self.gpu.name)))?;
        let mut rgba = Vec::with_capacity((4 * width * height) as usize);
        for y in 0..height as usize {
            let start = y * row as usize;
            rgba.extend_from_slice(&data[start..start + 4 * width as usize]);
        }
        drop(data);
        out.unmap();
        Ok(rgba)
    }
}

/// The triangles as vertices with their flat normals (non-finite triangles dropped).
fn vertices(triangles: &[Triangle]) -> Vec<Vertex> {
    triangles
        .iter()
        .filter(|t| t.p.iter().all(|p| p.iter().all(|c| c.is_finite())))
        .flat_map(|t| {
            let n = (t.p[1] - t.p[0]).cross(&(t.p[2] - t.p[0]));
            let n = if n.norm() > 0.0 {
                n.normalize()
            } else {
                Vector3::z()
            };
            t.p.map(|p| Vertex {
                position: [p.x as f32, p.y as f32, p.z as f32],
                normal: [n.x as f32, n.y as f32, n.z as f32],
                color: t.color,
            })
        })
        .collect()
}
