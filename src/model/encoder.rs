//! The encoder phi: RGB frame -> position state s_p (paper, "Model" and "Hyperparameters").
//!
//! Three 5x5 stride-2 convolutions (16, 32, 64 channels, padding 2, so 64 -> 32 -> 16 -> 8)
//! and fully connected layers of 128, 128 and k units, ReLU after every layer but the last.
//! Parameter names and layouts follow PyTorch (`conv1.weight` is out x in x 5 x 5, `fc1.weight`
//! is out x in, features flattened in C, H, W order), so Python can load `model.safetensors`
//! into the equivalent torch module unchanged.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, ensure};
use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub const CONV_CHANNELS: [usize; 3] = [16, 32, 64];
pub const HIDDEN: [usize; 2] = [128, 128];
pub const KERNEL: usize = 5;
pub const STRIDE: usize = 2;
pub const PADDING: usize = 2;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EncoderShape {
    pub image_size: usize,
    pub state_dim: usize,
}

impl EncoderShape {
    /// Side of the feature map after the three convolutions.
    pub fn conv_out_side(&self) -> usize {
        (0..3).fold(self.image_size, |s, _| (s + 2 * PADDING - KERNEL) / STRIDE + 1)
    }

    fn layers(&self) -> Vec<(String, Vec<usize>)> {
        let mut out = Vec::new();
        let mut cin = 3;
        for (i, &c) in CONV_CHANNELS.iter().enumerate() {
            out.push((format!("conv{}", i + 1), vec![c, cin, KERNEL, KERNEL]));
            cin = c;
        }
        let side = self.conv_out_side();
        let mut fin = cin * side * side;
        for (i, &h) in HIDDEN.iter().chain([self.state_dim].iter()).enumerate() {
            out.push((format!("fc{}", i + 1), vec![h, fin]));
            fin = h;
        }
        out
    }

    /// Multiply-adds x 2 of one forward pass of one image.
    pub fn forward_flops(&self) -> f64 {
        let mut side = self.image_size;
        let mut flops = 0.0;
        for (name, shape) in self.layers() {
            if name.starts_with("conv") {
                side = (side + 2 * PADDING - KERNEL) / STRIDE + 1;
                flops += 2.0 * (side * side * shape[0] * shape[1] * KERNEL * KERNEL) as f64;
            } else {
                flops += 2.0 * (shape[0] * shape[1]) as f64;
            }
        }
        flops
    }
}

/// The fused CPU op takes fc1's weight (the one large parameter) apart from the others.
const FC1_WEIGHT: &str = "fc1.weight";

/// The encoder's parameters as trainable variables, in layer order (weight, bias, ...).
pub struct Encoder {
    pub shape: EncoderShape,
    pub params: Vec<(String, Var)>,
    /// Use plain candle ops even where the fast CPU convolution applies (tests compare both).
    pub reference: bool,
    /// Which kernels the fast CPU path runs on.
    pub kernels: crate::kernels::conv::Kernels,
}

impl Encoder {
    /// PyTorch's default initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and
    /// biases, drawn from a seeded ChaCha8 stream so the same seed gives the same network.
    pub fn new(shape: EncoderShape, seed: u64, dtype: DType, device: &Device) -> Result<Encoder> {
        ensure!(shape.image_size >= 8 && shape.state_dim >= 1, "encoder needs image_size >= 8 and state_dim >= 1");
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut params = Vec::new();
        for (name, w_shape) in shape.layers() {
            let fan_in: usize = w_shape[1..].iter().product();
            let bound = 1.0 / (fan_in as f64).sqrt();
            let mut draw = |n: usize| -> Vec<f64> { (0..n).map(|_| rng.random_range(-bound..bound)).collect() };
            let w = Tensor::from_vec(draw(w_shape.iter().product()), w_shape.as_slice(), device)?.to_dtype(dtype)?;
            let b = Tensor::from_vec(draw(w_shape[0]), w_shape[0], device)?.to_dtype(dtype)?;
            params.push((format!("{name}.weight"), Var::from_tensor(&w)?));
            params.push((format!("{name}.bias"), Var::from_tensor(&b)?));
        }
        Ok(Encoder { shape, params, reference: false, kernels: Default::default() })
    }

    fn param(&self, i: usize) -> &Tensor {
        self.params[i].1.as_tensor()
    }

    /// `images`: N x H x W x 3 (NHWC, as frames are stored) in [0, 1]. Returns N x k position
    /// states. On the CPU in f32 the network runs as [`crate::kernels::conv`]'s fused op; otherwise
    /// (GPU, f64 gradient checks, or `reference = true`) as plain candle ops.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        let fast = !self.reference && images.device().is_cpu() && images.dtype() == DType::F32;
        let mut x = images.clone();
        if fast {
            // The whole network in one op (crate::kernels::conv), from the NHWC frames: every parameter but
            // fc1's weight packed in one flat tensor, fc1's weight apart.
            let small =
                self.params.iter().filter(|(name, _)| name != FC1_WEIGHT).map(|(_, v)| v.as_tensor().flatten_all());
            let small = small.collect::<candle_core::Result<Vec<_>>>()?;
            let fc1_weight = self.params.iter().find(|(name, _)| name == FC1_WEIGHT).context("encoder has no fc1")?;
            let mut layers = Vec::new();
            let mut cin = 3;
            for c in CONV_CHANNELS {
                layers.push((cin, c));
                cin = c;
            }
            let dense = [HIDDEN[0], HIDDEN[1], self.shape.state_dim];
            let geometry = (KERNEL, STRIDE, PADDING);
            let packed = Tensor::cat(&small, 0)?;
            return Ok(crate::kernels::conv::conv_stack(
                &x,
                &packed,
                fc1_weight.1.as_tensor(),
                (&layers, &dense),
                geometry,
                self.kernels,
            )?);
        }
        x = x.permute((0, 3, 1, 2))?.contiguous()?;
        for layer in 0..3 {
            let (w, b) = (self.param(2 * layer), self.param(2 * layer + 1));
            x = x.conv2d(w, PADDING, STRIDE, 1, 1)?;
            x = x.broadcast_add(&b.reshape((1, b.dim(0)?, 1, 1))?)?.relu()?;
        }
        x = x.flatten_from(1)?;
        for layer in 3..6 {
            let (w, b) = (self.param(2 * layer), self.param(2 * layer + 1));
            x = x.matmul(&w.t()?)?.broadcast_add(b)?;
            if layer < 5 {
                x = x.relu()?;
            }
        }
        Ok(x)
    }

    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.params.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())).collect()
    }

    /// Loads parameters saved by [`save_safetensors`], checking every name and shape.
    pub fn load(path: &Path, device: &Device) -> Result<(Encoder, HashMap<String, String>)> {
        let bytes = std::fs::read(path).with_context(|| format!("cannot read model {}", path.display()))?;
        let ctx = || format!("{}: not a valid pve model", path.display());
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).with_context(ctx)?;
        let info = meta.metadata().clone().unwrap_or_default();
        let get = |k: &str| -> Result<usize> {
            info.get(k).and_then(|v| v.parse().ok()).with_context(|| format!("{}: metadata '{k}' missing", ctx()))
        };
        let shape = EncoderShape { image_size: get("image_size")?, state_dim: get("state_dim")? };
        let tensors = candle_core::safetensors::load_buffer(&bytes, device).with_context(ctx)?;
        let mut enc = Encoder::new(shape, 0, DType::F32, device)?;
        for (name, var) in &enc.params {
            let t = tensors.get(name).with_context(|| format!("{}: tensor '{name}' missing", ctx()))?;
            ensure!(
                t.dims() == var.dims(),
                "{}: tensor '{name}' has shape {:?}, expected {:?}",
                ctx(),
                t.dims(),
                var.dims()
            );
            var.set(&t.to_dtype(DType::F32)?)?;
        }
        enc.shape = shape;
        Ok((enc, info))
    }
}
