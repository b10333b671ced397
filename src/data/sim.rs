//! One running instance of a task: MuJoCo model + data, and optionally an offscreen renderer for
//! one camera. A renderer's GL context belongs to the thread that made it, so every worker
//! thread builds its own `Simulator`.

use anyhow::{Context, Result, bail, ensure};
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use crate::data::task::Task;

/// Smallest and largest image side we accept: below 8 px nothing is visible, above 1024 px a
/// dataset of the paper's size would not fit in memory.
pub const MIN_SIZE: usize = 8;
pub const MAX_SIZE: usize = 1024;

pub struct Simulator {
    task: Task,
    data: MjData<Box<MjModel>>,
    renderer: Option<MjRenderer>,
    size: usize,
    /// Each frame pixel is the mean of `supersample` x `supersample` rendered pixels.
    supersample: usize,
}

impl Simulator {
    /// A simulator without a renderer (re-simulation, true-state control).
    pub fn headless(task: Task) -> Result<Self> {
        let model = load_model(task, 0)?;
        Ok(Simulator { task, data: MjData::new(Box::new(model)), renderer: None, size: 0, supersample: 1 })
    }

    /// A simulator that renders `size` x `size` RGB frames from `camera`, each pixel the mean
    /// of `supersample` x `supersample` rendered pixels (1: one sample per pixel).
    pub fn with_camera(task: Task, camera: &str, size: usize, supersample: usize) -> Result<Self> {
        let camera = task.camera(camera)?;
        check_size(size)?;
        check_supersample(size, supersample)?;
        let rendered = size * supersample;
        let model = load_model(task, rendered)?;
        let cam_id =
            model.camera(camera).with_context(|| format!("task '{task}': camera '{camera}' missing from its MJCF"))?.id;
        let renderer = MjRenderer::builder()
            .width(rendered as u32)
            .height(rendered as u32)
            .camera(MjvCamera::new_fixed(cam_id))
            .build(&model)
            .map_err(|e| {
                anyhow::anyhow!(
                    "cannot open a headless EGL rendering context ({e}); the Debian packages \
                     libegl1 libegl-mesa0 libgl1-mesa-dri provide one (./setup.sh deps installs them)"
                )
            })?;
        Ok(Simulator { task, data: MjData::new(Box::new(model)), renderer: Some(renderer), size, supersample })
    }

    pub fn task(&self) -> Task {
        self.task
    }

    pub fn nq(&self) -> usize {
        self.data.qpos().len()
    }

    pub fn nv(&self) -> usize {
        self.data.qvel().len()
    }

    /// Physics timestep of the model, seconds.
    pub fn timestep(&self) -> f64 {
        self.data.model().opt().timestep
    }

    /// Sets the state and recomputes everything derived from it; time restarts at 0.
    pub fn reset(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    pub fn time(&self) -> f64 {
        self.data.time()
    }

    /// Applies `action` (clipped to the actuators' range by MuJoCo) for one control step.
    pub fn step(&mut self, action: &[f64]) {
        self.data.ctrl_mut().copy_from_slice(action);
        for _ in 0..self.task.substeps() {
            self.data.step();
        }
        // Positions/velocity-dependent quantities (camera targets) must match the new state.
        self.data.forward();
    }

    /// Renders the current state and appends the RGB bytes (row-major, top row first).
    pub fn render_into(&mut self, out: &mut Vec<u8>) -> Result<()> {
        let Some(renderer) = self.renderer.as_mut() else {
            bail!("this simulator was built without a camera");
        };
        renderer.sync_data(&mut self.data).map_err(|e| anyhow::anyhow!("render: {e}"))?;
        renderer.render().map_err(|e| anyhow::anyhow!("render: {e}"))?;
        let rgb = renderer.rgb_flat().context("render: RGB buffer disabled")?;
        let (n, k) = (self.size, self.supersample);
        ensure!(rgb.len() == n * k * n * k * 3, "render: unexpected buffer size");
        if k == 1 {
            out.extend_from_slice(rgb);
            return Ok(());
        }
        // Box filter: a frame pixel's value is its area's mean colour, so an edge that crosses
        // a pixel shades it by the share of samples it covers, and motion within a pixel shows
        // in steps of 1/supersample pixel instead of only where an edge crosses its centre.
        let (row, area) = (n * k * 3, (k * k) as u32);
        for y in 0..n {
            for x in 0..n {
                for c in 0..3 {
                    let mut sum = 0u32;
                    for dy in 0..k {
                        let start = (y * k + dy) * row + x * k * 3 + c;
                        sum += (0..k).map(|dx| rgb[start + dx * 3] as u32).sum::<u32>();
                    }
                    out.push(((sum + area / 2) / area) as u8);
                }
            }
        }
        Ok(())
    }
}

/// Largest rendered side (frame side x supersample), the offscreen buffer's.
pub const MAX_RENDERED: usize = 4096;

pub fn check_supersample(size: usize, supersample: usize) -> Result<()> {
    ensure!(
        (1..=8).contains(&supersample) && size * supersample <= MAX_RENDERED,
        "supersample = {supersample}: expected 1 to 8, with size x supersample ({size} x {supersample}) at most \
         {MAX_RENDERED} px"
    );
    Ok(())
}

pub fn check_size(size: usize) -> Result<()> {
    ensure!(
        (MIN_SIZE..=MAX_SIZE).contains(&size),
        "image size {size} px is out of range: expected {MIN_SIZE} to {MAX_SIZE}"
    );
    Ok(())
}

fn load_model(task: Task, size: usize) -> Result<MjModel> {
    let mut model = MjModel::from_xml_string(task.mjcf())
        .map_err(|e| anyhow::anyhow!("task '{task}': MJCF does not compile: {e}"))?;
    if size > 0 {
        // The offscreen buffer must be at least as large as the frames we read.
        let global = &mut model.vis_mut().global;
        global.offwidth = size as i32;
        global.offheight = size as i32;
    }
    Ok(model)
}

/// The version string of the MuJoCo library we are linked against.
pub fn mujoco_version() -> &'static str {
    mujoco_rs::mujoco_version()
}
