//! The wgpu backend of the layered-depth-image collision (`ldi.wgsl`): the same boundary
//! crossings as [`incise_fem::collide::CpuLdi`], computed in f32 by compute shaders.

use crate::Gpu;
use incise_fem::collide::{Boundary, Intersections, LdiBackend, LdiError, Mesh, RayGrid};

/// Most layers a ray may hold on the GPU (the shader's private arrays).
pub const MAX_LAYERS: u32 = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    counts: [u32; 4],
    ray_off: [u32; 4],
    limits: [u32; 4],
    scale: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct Record {
    axis: u32,
    ray: u32,
    layer: u32,
    tri: u32,
    pa: u32,
    pb: u32,
    b0: f32,
    b1: f32,
    depth: f32,
    dv: f32,
}

const NODE_BYTES: u64 = 20;
const RECORD_BYTES: u64 = std::mem::size_of::<Record>() as u64;
const COUNTERS: usize = 5;
/// Invocations per row of a 2-D dispatch (65535 workgroups of 64 is the per-dimension limit).
const ROW: u32 = 65535 * 64;

/// Buffers that grow with the mesh and the images (kept between steps).
struct Buffers {
    pos: wgpu::Buffer,
    pos_cap: u64,
    tris: wgpu::Buffer,
    tris_cap: u64,
    heads: wgpu::Buffer,
    heads_cap: u64,
    nodes: wgpu::Buffer,
    nodes_cap: u64,
    records: wgpu::Buffer,
    records_cap: u64,
    counters: wgpu::Buffer,
    readback: wgpu::Buffer,
    readback_cap: u64,
}

/// The GPU LDI backend on one adapter.
pub struct GpuLdi {
    gpu: Gpu,
    layout: wgpu::BindGroupLayout,
    raster: wgpu::ComputePipeline,
    sweep: wgpu::ComputePipeline,
    params: wgpu::Buffer,
    buf: Option<Buffers>,
    /// The triangles last uploaded (re-uploaded only when they change).
    uploaded: Vec<[u32; 4]>,
    /// `uploaded` is what the triangle buffer holds.
    tris_on_gpu: bool,
    /// Positions of this call in pixel units (kept to reuse its allocation).
    pos: Vec<[f32; 4]>,
}

fn storage(
    device: &wgpu::Device,
    label: &str,
    size: u64,
    extra: wgpu::BufferUsages,
) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: size.max(16),
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | extra,
        mapped_at_creation: false,
    })
}

impl GpuLdi {
    pub fn new(gpu: Gpu) -> Self {
        let device = &gpu.device;
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("ldi.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("ldi.wgsl").into()),
        });
        let entry = |binding: u32, ty: wgpu::BufferBindingType| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let ro = wgpu::BufferBindingType::Storage { read_only: true };
        let rw = wgpu::BufferBindingType::Storage { read_only: false };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("ldi"),
            entries: &[
                entry(0, wgpu::BufferBindingType::Uniform),
                entry(1, ro),
                entry(2, ro),
                entry(3, rw),
                entry(4, rw),
                entry(5, rw),
                entry(6, rw),
            ],
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("ldi"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = |entry: &str| {
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            })
        };
        let (raster, sweep) = (pipeline("raster"), pipeline("sweep"));
        let params = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("ldi params"),
            size: std::mem::size_of::<Params>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        GpuLdi {
            gpu,
            layout,
            raster,
            sweep,
            params,
            buf: None,
            uploaded: Vec::new(),
            tris_on_gpu: false,
            pos: Vec::new(),
        }
    }

    /// Make sure every buffer holds what this call needs; a new one is empty.
    fn ensure(&mut self, verts: u64, tris: u64, rays: u64, nodes: u64, records: u64) {
        let device = &self.gpu.device;
        let grow = |n: u64| n.next_power_of_two().max(1024);
        let counters_bytes = (COUNTERS * 4) as u64;
        let need_rb = (counters_bytes + records * RECORD_BYTES).max(counters_bytes);
        let fits = |b: &Buffers| {
            b.pos_cap >= verts
                && b.tris_cap >= tris
                && b.heads_cap >= rays
                && b.nodes_cap >= nodes
                && b.records_cap >= records
                && b.readback_cap >= need_rb
        };
        if self.buf.as_ref().is_some_and(fits) {
            return;
        }
        let old = self.buf.take();
        let cap = |now: Option<u64>, n: u64| now.filter(|&c| c >= n).unwrap_or(grow(n));
        let pos_cap = cap(old.as_ref().map(|b| b.pos_cap), verts);
        let tris_cap = cap(old.as_ref().map(|b| b.tris_cap), tris);
        let heads_cap = cap(old.as_ref().map(|b| b.heads_cap), rays);
        let nodes_cap = cap(old.as_ref().map(|b| b.nodes_cap), nodes);
        let records_cap = cap(old.as_ref().map(|b| b.records_cap), records);
        let readback_cap = counters_bytes + records_cap * RECORD_BYTES;
        let none = wgpu::BufferUsages::empty();
        let src = wgpu::BufferUsages::COPY_SRC;
        self.buf = Some(Buffers {
            pos: storage(device, "ldi positions", pos_cap * 16, none),
            pos_cap,
            tris: storage(device, "ldi triangles", tris_cap * 16, none),
            tris_cap,
            heads: storage(device, "ldi heads", heads_cap * 4, none),
            heads_cap,
            nodes: storage(device, "ldi nodes", nodes_cap * NODE_BYTES, none),
            nodes_cap,
            records: storage(device, "ldi records", records_cap * RECORD_BYTES, src),
            records_cap,
            counters: storage(device, "ldi counters", counters_bytes, src),
            readback: device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("ldi readback"),
                size: readback_cap,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
            readback_cap,
        });
        // new triangle buffer: upload again
        self.tris_on_gpu = false;
    }

    fn read(&self, bytes: u64) -> Result<Vec<u8>, LdiError> {
        let b = self.buf.as_ref().expect("buffers");
        let slice = b.readback.slice(..bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.gpu
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| {
                LdiError::Device(format!("{}: waiting for the GPU: {e}", self.gpu.name))
            })?;
        rx.recv()
            .map_err(|e| LdiError::Device(e.to_string()))?
            .map_err(|e| {
                LdiError::Device(format!("{}: mapping the results: {e}", self.gpu.name))
            })?;
        let out = slice
            .get_mapped_range()
            .map_err(|e| LdiError::Device(format!("{}: mapping the results: {e}", self.gpu.name)))?
            .to_vec();
        b.readback.unmap();
        Ok(out)
    }

    /// One pass over both kernels; the counters tell whether the lists were long enough.
    fn run(
        &mut self,
        grid: &RayGrid,
        n_tri: u32,
        max_layers: u32,
    ) -> Result<[u32; COUNTERS], LdiError> {
        let b = self.buf.as_ref().expect("buffers");
        let device = &self.gpu.device;
        let queue = &self.gpu.queue;
        let r: [u32; 3] = std::array::from_fn(|a| grid.rays(a) as u32);
        let params = Params {
            counts: [grid.counts[0], grid.counts[1], grid.counts[2], n_tri],
            ray_off: [0, r[0], r[0] + r[1], r[0] + r[1] + r[2]],
            limits: [max_layers, b.nodes_cap as u32, b.records_cap as u32, ROW],
            scale: [
                grid.pixel as f32,
                (grid.pixel * grid.pixel) as f32,
                0.0,
                0.0,
            ],
        };
        queue.write_buffer(&self.params, 0, bytemuck::bytes_of(&params));
        let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("ldi"),
            layout: &self.layout,
            entries: &[
                (0, &self.params),
                (1, &b.pos),
                (2, &b.tris),
                (3, &b.heads),
                (4, &b.nodes),
                (5, &b.counters),
                (6, &b.records),
            ]
            .map(|(i, buf)| wgpu::BindGroupEntry {
                binding: i,
                resource: buf.as_entire_binding(),
            }),
        });
        let mut enc = device.create_command_encoder(&Default::default());
        let total_rays = params.ray_off[3] as u64;
        enc.clear_buffer(
            &b.heads,
            0,
            Some((total_rays * 4).max(4).next_multiple_of(4)),
        );
        enc.clear_buffer(&b.counters, 0, None);
        let groups = |n: u64| {
            let g = n.div_ceil(64).max(1);
            let x = g.min(65535) as u32;
            (x, g.div_ceil(x as u64) as u32)
        };
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_bind_group(0, &bind, &[]);
            pass.set_pipeline(&self.raster);
            let (x, y) = groups(3 * n_tri as u64);
            pass.dispatch_workgroups(x, y, 1);
        }
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            pass.set_bind_group(0, &bind, &[]);
            pass.set_pipeline(&self.sweep);
            let (x, y) = groups(total_rays);
            pass.dispatch_workgroups(x, y, 1);
        }
        enc.copy_buffer_to_buffer(&b.counters, 0, &b.readback, 0, (COUNTERS * 4) as u64);
        queue.submit([enc.finish()]);
        let raw = self.read((COUNTERS * 4) as u64)?;
        // a Vec<u8> need not be aligned for u32: copy out
        let c: Vec<u32> = bytemuck::pod_collect_to_vec(&raw);
        Ok(std::array::from_fn(|i| c[i]))
    }
}

impl LdiBackend for GpuLdi {
    fn name(&self) -> String {
        self.gpu.name.clone()
    }

    fn intersect(
        &mut self,
        mesh: &Mesh,
        grid: &RayGrid,
        max_layers: u32,
    ) -> Result<Intersections, LdiError> {
        if max_layers > MAX_LAYERS {
            return Err(LdiError::Limit(format!(
                "max_layers {max_layers}: the GPU path holds at most {MAX_LAYERS} per ray"
            )));
        }
        let n_tri = mesh.triangles.len() as u64;
        if n_tri == 0 {
            return Ok(Intersections::default());
        }
        if 3 * n_tri > ROW as u64 * 65535 || grid.total_rays() > u32::MAX as u64 / 2 {
            return Err(LdiError::Limit(format!(
                "{n_tri} triangles, {} rays: too many for one dispatch",
                grid.total_rays()
            )));
        }
        // positions in pixel units from the grid origin (small numbers: f32 keeps them exact
        // to ~1e-7 of the box)
        let h = grid.pixel;
        let mut pos = std::mem::take(&mut self.pos);
        pos.clear();
        pos.extend(mesh.positions.iter().map(|p| {
            let q: [f64; 3] = std::array::from_fn(|d| (p[d] - grid.origin[d]) / h);
            [q[0] as f32, q[1] as f32, q[2] as f32, 0.0]
        }));
        // triangles change only with a cut: compare before rebuilding
        let tri = |(t, &p): (&[u32; 3], &u32)| [t[0], t[1], t[2], p];
        let same = self.uploaded.len() == mesh.triangles.len()
            && self
                .uploaded
                .iter()
                .zip(mesh.triangles.iter().zip(mesh.part))
                .all(|(u, t)| *u == tri(t));
        if !same {
            self.uploaded.clear();
            self.uploaded
                .extend(mesh.triangles.iter().zip(mesh.part).map(tri));
            self.tris_on_gpu = false;
        }
        let result = self.upload_and_run(&pos, grid, n_tri, max_layers);
        self.pos = pos;
        result
    }
}

impl GpuLdi {
    fn upload_and_run(
        &mut self,
        pos: &[[f32; 4]],
        grid: &RayGrid,
        n_tri: u64,
        max_layers: u32,
    ) -> Result<Intersections, LdiError> {
        // first guess of the list sizes: the last ones, or a few per triangle
        let (mut nodes, mut records) = self
            .buf
            .as_ref()
            .map(|b| (b.nodes_cap, b.records_cap))
            .unwrap_or((8 * n_tri, n_tri));
        for _attempt in 0..4 {
            self.ensure(pos.len() as u64, n_tri, grid.total_rays(), nodes, records);
            let b = self.buf.as_ref().expect("buffers");
            self.gpu
                .queue
                .write_buffer(&b.pos, 0, bytemuck::cast_slice(pos));
            if !self.tris_on_gpu {
                self.gpu
                    .queue
                    .write_buffer(&b.tris, 0, bytemuck::cast_slice(&self.uploaded));
                self.tris_on_gpu = true;
            }
            let (ncap, rcap) = (b.nodes_cap, b.records_cap);
            let c = self.run(grid, n_tri as u32, max_layers)?;
            if c[0] as u64 > ncap || c[1] as u64 > rcap {
                nodes = nodes.max(c[0] as u64 + 1);
                records = records.max(c[1] as u64 + 1);
                continue;
            }
            let n = c[1] as u64;
            let b = self.buf.as_ref().expect("buffers");
            let mut enc = self.gpu.device.create_command_encoder(&Default::default());
            if n > 0 {
                enc.copy_buffer_to_buffer(&b.records, 0, &b.readback, 0, n * RECORD_BYTES);
            }
            self.gpu.queue.submit([enc.finish()]);
            let raw = if n > 0 {
                self.read(n * RECORD_BYTES)?
            } else {
                Vec::new()
            };
            let recs: Vec<Record> = bytemuck::pod_collect_to_vec(&raw);
            return Ok(Intersections {
                boundaries: recs
                    .iter()
                    .map(|r| Boundary {
                        axis: r.axis,
                        ray: r.ray,
                        layer: r.layer,
                        triangle: r.tri,
                        parts: [r.pa, r.pb],
                        bary: [r.b0 as f64, r.b1 as f64],
                        depth: r.depth as f64,
                        dv: r.dv as f64,
                    })
                    .collect(),
                fragments: c[4] as u64,
                rays_overflowed: c[2] as u64,
                rays_broken: c[3] as u64,
            });
        }
        Err(LdiError::Limit(format!(
            "{}: the crossing lists kept overflowing",
            self.gpu.name
        )))
    }
}

// the fem node moves its backend into its own thread
const _: fn() = || {
    fn send<T: Send>() {}
    send::<GpuLdi>();
};
