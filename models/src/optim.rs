//! Adam (no weight decay, as the paper) with inspectable moments, so they can be checkpointed,
//! and global gradient-norm clipping.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::error::Result;

pub struct Adam {
    names: Vec<String>,
    vars: Vec<Var>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Updates applied so far (bias correction).
    pub t: usize,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Adam {
    /// `vars` sorted by name for a stable order.
    pub fn new(mut vars: Vec<(String, Var)>) -> Result<Self> {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars.iter().map(|(_, v)| v.as_tensor().zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        let v = vars.iter().map(|(_, v)| v.as_tensor().zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        let (names, vars) = vars.into_iter().unzip();
        Ok(Self { names, vars, m, v, t: 0, beta1: 0.9, beta2: 0.999, eps: 1e-8 })
    }

    pub fn vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.names.iter().map(|s| s.as_str()).zip(self.vars.iter())
    }

    /// √(Σ‖g‖²) over all variables with a gradient (may be NaN/Inf).
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut parts = Vec::new();
        for v in &self.vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                parts.push(g.sqr()?.sum_all()?);
            }
        }
        if parts.is_empty() {
            return Ok(0.0);
        }
        let total = Tensor::stack(&parts, 0)?.sum_all()?.to_scalar::<f32>()? as f64;
        Ok(total.sqrt())
    }

    /// One Adam update with learning rate `lr`, gradients scaled by `scale` (clipping).
    pub fn step(&mut self, grads: &GradStore, lr: f64, scale: f64) -> Result<()> {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        for i in 0..self.vars.len() {
            let Some(g) = grads.get(self.vars[i].as_tensor()) else { continue };
            let g = if scale != 1.0 { (g * scale)? } else { g.clone() };
            let m = ((&self.m[i] * self.beta1)? + (&g * (1.0 - self.beta1))?)?;
            let v = ((&self.v[i] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
            let denom = (v.affine(1.0 / bc2, 0.0)?.sqrt()? + self.eps)?;
            let upd = (m.affine(lr / bc1, 0.0)? / denom)?;
            let p = self.vars[i].as_tensor().sub(&upd)?;
            self.vars[i].set(&p)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    /// Moments as named tensors (`m.<name>`, `v.<name>`).
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (i, n) in self.names.iter().enumerate() {
            out.insert(format!("m.{n}"), self.m[i].clone());
            out.insert(format!("v.{n}"), self.v[i].clone());
        }
        out
    }

    /// Restore moments saved by `state_tensors`.
    pub fn load_state(&mut self, mut state: HashMap<String, Tensor>, t: usize) -> Result<()> {
        for (i, n) in self.names.iter().enumerate() {
            let m = state.remove(&format!("m.{n}"));
            let v = state.remove(&format!("v.{n}"));
            match (m, v) {
                (Some(m), Some(v)) => {
                    self.m[i] = m.to_device(self.vars[i].device())?;
                    self.v[i] = v.to_device(self.vars[i].device())?;
                }
                _ => return Err(crate::error::Error::InvalidConfig(format!("optimizer state lacks `{n}`"))),
            }
        }
        self.t = t;
        Ok(())
    }

    /// Whether every parameter is finite.
    pub fn params_finite(&self) -> Result<bool> {
        let parts = self.vars.iter().map(|v| v.as_tensor().sum_all()).collect::<candle_core::Result<Vec<_>>>()?;
        if parts.is_empty() {
            return Ok(true);
        }
        Ok(Tensor::stack(&parts, 0)?.sum_all()?.to_scalar::<f32>()?.is_finite())
    }

    /// Deep copies of the parameters and moments (the guard's in-memory snapshot).
    pub fn snapshot(&self) -> Result<Snapshot> {
        Ok(Snapshot {
            params: self.vars.iter().map(|v| v.as_tensor().copy()).collect::<candle_core::Result<_>>()?,
            m: self.m.iter().map(|t| t.copy()).collect::<candle_core::Result<_>>()?,
            v: self.v.iter().map(|t| t.copy()).collect::<candle_core::Result<_>>()?,
            t: self.t,
        })
    }

    pub fn restore(&mut self, s: &Snapshot) -> Result<()> {
        for (i, p) in s.params.iter().enumerate() {
            self.vars[i].set(p)?;
            self.m[i] = s.m[i].copy()?;
            self.v[i] = s.v[i].copy()?;
        }
        self.t = s.t;
        Ok(())
    }
}

/// Parameters and optimizer moments at some step.
pub struct Snapshot {
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: usize,
}
