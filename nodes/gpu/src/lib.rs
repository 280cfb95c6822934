//! incise-gpu: the wgpu paths of incise. [`render`] draws the deformed surface offscreen to PNG;
//! [`ldi`] is the GPU backend of the collision between cut parts (paper §3, Fig. 10), the twin
//! of `incise_fem::collide::CpuLdi`. Both run headless on any adapter, a CPU one included
//! (Mesa's lavapipe: Debian `mesa-vulkan-drivers`).

pub mod collision;
pub mod ldi;
pub mod render;

pub use ldi::GpuLdi;

/// No adapter, or the device would not open.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error(
        "no GPU adapter{0} (a CPU one will do: install Debian's mesa-vulkan-drivers for lavapipe)"
    )]
    NoAdapter(String),
    #[error("{adapter}: the device would not open: {why}")]
    Device { adapter: String, why: String },
    #[error("{0}")]
    Other(String),
}

/// An open device on one adapter.
#[derive(Clone)]
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    /// "name (device type, backend)", what reports and logs show.
    pub name: String,
}

impl Gpu {
    /// The first adapter (a discrete or integrated GPU before a CPU one); `INCISE_ADAPTER`
    /// picks the one whose name contains it. `WGPU_BACKEND` (e.g. `vulkan`, `gl`) is honoured.
    pub fn new() -> Result<Gpu, GpuError> {
        // Vulkan first; GL only where Vulkan has nothing (probing GL's EGL displays prints
        // warnings on a headless machine)
        let from_env = wgpu::Backends::from_env();
        let mut adapters = Vec::new();
        for backends in match from_env {
            Some(b) => vec![b],
            None => vec![wgpu::Backends::VULKAN, wgpu::Backends::GL],
        } {
            let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
            desc.backends = backends;
            let instance = wgpu::Instance::new(desc);
            adapters = pollster::block_on(instance.enumerate_adapters(backends));
            if !adapters.is_empty() {
                break;
            }
        }
        let rank = |a: &wgpu::Adapter| match a.get_info().device_type {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Cpu => 3,
            wgpu::DeviceType::Other => 4,
        };
        // Vulkan before GL on the same device
        adapters.sort_by_key(|a| (rank(a), a.get_info().backend != wgpu::Backend::Vulkan));
        let wanted = std::env::var("INCISE_ADAPTER").ok();
        let names: Vec<String> = adapters.iter().map(|a| describe(&a.get_info())).collect();
        let adapter = adapters
            .into_iter()
            .find(|a| {
                wanted
                    .as_ref()
                    .is_none_or(|w| a.get_info().name.to_lowercase().contains(&w.to_lowercase()))
            })
            .ok_or_else(|| {
                GpuError::NoAdapter(match (&wanted, names.is_empty()) {
                    (Some(w), false) => format!(
                        " named like INCISE_ADAPTER={w:?} among: {}",
                        names.join("; ")
                    ),
                    (Some(w), true) => format!(" named like INCISE_ADAPTER={w:?}"),
                    _ => String::new(),
                })
            })?;
        let info = adapter.get_info();
        let name = describe(&info);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("incise"),
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device {
            adapter: name.clone(),
            why: e.to_string(),
        })?;
        Ok(Gpu {
            device,
            queue,
            info,
            name,
        })
    }
}

fn describe(i: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", i.name, i.device_type, i.backend)
}
