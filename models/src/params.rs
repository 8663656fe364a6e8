//! Seeded parameter creation.
//!
//! `Device::Cpu.set_seed` errors in candle 0.11 and `VarMap`'s random inits use an unseeded thread
//! RNG, so every trainable tensor is initialised here from our own `StdRng` and registered in a
//! `VarMap` under its checkpoint name (so `VarMap::save`/`load` work as usual).

use std::cell::RefCell;
use std::rc::Rc;

use candle_core::{Device, Shape, Tensor, Var};
use candle_nn::VarMap;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

use crate::error::Result;

/// How a parameter starts.
#[derive(Debug, Clone, Copy)]
pub enum Init {
    Zeros,
    /// U(-a, a).
    Uniform(f64),
    /// U(lo, hi).
    UniformIn(f64, f64),
    /// N(0, std²).
    Normal(f64),
}

/// A `VarBuilder`-like handle: a name prefix, the shared `VarMap` and the shared seeded RNG.
#[derive(Clone)]
pub struct ParamBuilder {
    map: VarMap,
    prefix: String,
    rng: Rc<RefCell<StdRng>>,
    device: Device,
    frozen: bool,
}

impl ParamBuilder {
    pub fn new(map: &VarMap, seed: u64, device: &Device) -> Self {
        Self {
            map: map.clone(),
            prefix: String::new(),
            rng: Rc::new(RefCell::new(StdRng::seed_from_u64(seed))),
            device: device.clone(),
            frozen: false,
        }
    }

    /// For inference: the model's layers get the variables' tensors detached (the same storage,
    /// so loading the `VarMap` still sets them), and nothing computed from them records a graph.
    /// candle keeps every intermediate of a tracked computation alive until its result is dropped;
    /// untracked, each is freed as soon as it is used.
    pub fn frozen(map: &VarMap, seed: u64, device: &Device) -> Self {
        Self { frozen: true, ..Self::new(map, seed, device) }
    }

    /// A builder whose names are prefixed by `name.`.
    pub fn pp(&self, name: &str) -> Self {
        let prefix = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        Self { prefix, ..self.clone() }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Create and register a trainable f32 tensor.
    pub fn get(&self, shape: impl Into<Shape>, name: &str, init: Init) -> Result<Tensor> {
        let shape: Shape = shape.into();
        let n = shape.elem_count();
        let mut rng = self.rng.borrow_mut();
        let data: Vec<f32> = match init {
            Init::Zeros => vec![0.0; n],
            Init::Uniform(a) => (0..n).map(|_| rng.gen_range(-a..a) as f32).collect(),
            Init::UniformIn(lo, hi) => (0..n).map(|_| rng.gen_range(lo..hi) as f32).collect(),
            Init::Normal(s) => {
                let d = Normal::new(0.0, s).expect("valid std");
                (0..n).map(|_| d.sample(&mut *rng) as f32).collect()
            }
        };
        let t = Tensor::from_vec(data, shape, &self.device)?;
        let var = Var::from_tensor(&t)?;
        let full = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        self.map.data().lock().expect("varmap lock").insert(full, var.clone());
        Ok(if self.frozen { var.as_tensor().detach() } else { var.as_tensor().clone() })
    }
}

/// A fully connected layer, PyTorch's default init (U(±1/√fan_in) for weight and bias).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor, // (out, in)
    bias: Tensor,   // (out)
}

impl Linear {
    pub fn new(pb: ParamBuilder, in_dim: usize, out_dim: usize) -> Result<Self> {
        let a = 1.0 / (in_dim as f64).sqrt();
        let weight = pb.get((out_dim, in_dim), "weight", Init::Uniform(a))?;
        let bias = pb.get(out_dim, "bias", Init::Uniform(a))?;
        Ok(Self { weight, bias })
    }

    /// Xavier-normal weight with a gain, zero bias (the kernel MLP's init).
    pub fn new_xavier(pb: ParamBuilder, in_dim: usize, out_dim: usize, gain: f64) -> Result<Self> {
        let std = gain * (2.0 / (in_dim + out_dim) as f64).sqrt();
        let weight = pb.get((out_dim, in_dim), "weight", Init::Normal(std))?;
        let bias = pb.get(out_dim, "bias", Init::Zeros)?;
        Ok(Self { weight, bias })
    }

    /// x: (N, in) -> (N, out)
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::profile::time("decoder matmuls", || {
            let (out_dim, in_dim) = self.weight.dims2()?;
            crate::profile::matmul(x.elem_count() / in_dim.max(1), in_dim, out_dim);
            Ok(x.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?)
        })
    }
}
