//! Adam (no weight decay, as the paper) with inspectable moments, so they can be checkpointed,
//! and global gradient-norm clipping.

use std::collections::HashMap;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, InplaceOp2, InplaceOp3, Layout, Tensor, Var};

use crate::error::Result;
use crate::grid::contiguous;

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
    /// The in-place CPU update (off: the composed one every device has; tests compare them).
    fused: bool,
}

impl Adam {
    /// `vars` sorted by name for a stable order.
    pub fn new(mut vars: Vec<(String, Var)>) -> Result<Self> {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars.iter().map(|(_, v)| v.as_tensor().zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        let v = vars.iter().map(|(_, v)| v.as_tensor().zeros_like()).collect::<candle_core::Result<Vec<_>>>()?;
        let (names, vars) = vars.into_iter().unzip();
        Ok(Self { names, vars, m, v, t: 0, beta1: 0.9, beta2: 0.999, eps: 1e-8, fused: true })
    }

    pub fn vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.names.iter().map(|s| s.as_str()).zip(self.vars.iter())
    }

    /// √(Σ‖g‖²) over all variables with a gradient (may be NaN/Inf). On the CPU one pass over each
    /// gradient, a large one in pieces on the thread pool, summed in a fixed order.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut total = 0f64;
        for v in &self.vars {
            let Some(g) = grads.get(v.as_tensor()) else { continue };
            total += match with_cpu_values(g, squares) {
                Some(t) => t,
                None => g.sqr()?.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?,
            };
        }
        Ok(total.sqrt())
    }

    /// Adds the gradients of `other` (another shard's backward pass) into `sum`, per variable; on
    /// the CPU in place, a large gradient in pieces on the thread pool. In place is safe because
    /// each gradient in a store is its own tensor: the result of the backward pass's own sum (or a
    /// lookup's buffer, [`crate::grid::backward`]), which nothing else reads.
    pub fn accumulate(&self, sum: &mut GradStore, other: &GradStore) -> Result<()> {
        for v in &self.vars {
            let Some(x) = other.get(v.as_tensor()) else { continue };
            match sum.get(v.as_tensor()) {
                Some(acc) if acc.device().is_cpu() && acc.dtype() == candle_core::DType::F32 && acc.is_contiguous() && x.dtype() == candle_core::DType::F32 => {
                    acc.inplace_op2(&x.contiguous()?, &Pairwise { what: "the gradient sum", f: |a: &mut f32, b: f32| *a += b })?;
                }
                Some(acc) => {
                    let total = (acc + x)?;
                    sum.insert(v.as_tensor(), total);
                }
                None => {
                    sum.insert(v.as_tensor(), x.clone());
                }
            }
        }
        Ok(())
    }

    /// One Adam update with learning rate `lr`, gradients scaled by `scale` (clipping). On the CPU
    /// the moments and the parameters are updated in place, one pass each ([`Pairwise`],
    /// [`Update`]), a large variable's pass in pieces on the thread pool: the composed update
    /// allocates about ten temporaries per variable, which for a frame volume of millions of
    /// values costs more than the step's backward pass.
    pub fn step(&mut self, grads: &GradStore, lr: f64, scale: f64) -> Result<()> {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        for i in 0..self.vars.len() {
            let Some(g) = grads.get(self.vars[i].as_tensor()) else { continue };
            let p = self.vars[i].as_tensor();
            let fused = self.fused && [p, &self.m[i], &self.v[i], g].iter().all(|t| t.device().is_cpu() && t.dtype() == candle_core::DType::F32) && [p, &self.m[i], &self.v[i]].iter().all(|t| t.is_contiguous());
            if fused {
                let g = g.contiguous()?;
                // m ← β₁·m + (1 − β₁)·(s·g), v ← β₂·v + (1 − β₂)·(s·g)². The closures take the
                // constants by value (`move`): by reference, the passes ran about 1.5× slower.
                let (b1, b2, s) = (self.beta1 as f32, self.beta2 as f32, scale as f32);
                self.m[i].inplace_op2(&g, &Pairwise { what: "the first moment", f: move |m: &mut f32, g: f32| *m = b1 * *m + (1.0 - b1) * (s * g) })?;
                self.v[i].inplace_op2(&g, &Pairwise { what: "the second moment", f: move |v: &mut f32, g: f32| {
                    let g = s * g;
                    *v = b2 * *v + (1.0 - b2) * (g * g)
                } })?;
                p.inplace_op3(&self.m[i], &self.v[i], &Update { lr: (lr / bc1) as f32, bc2: bc2 as f32, eps: self.eps as f32 })?;
                continue;
            }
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

/// Values per piece of an in-place pass: large variables (the planes, the frame volume) are
/// updated piece by piece on the thread pool, small ones on this thread. Each value's update is the
/// same whichever piece holds it, so the result does not depend on the thread count.
const PIECE: usize = 1 << 16;

/// Runs `f(offset, piece)` over `values` in pieces side by side on the thread pool.
fn split(values: &mut [f32], f: impl Fn(usize, &mut [f32]) + Sync) {
    use rayon::prelude::*;
    if values.len() <= PIECE {
        f(0, values);
    } else {
        values.par_chunks_mut(PIECE).enumerate().for_each(|(k, piece)| f(k * PIECE, piece));
    }
}

fn f32_slice_mut<'a>(s: &'a mut CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a mut [f32]> {
    let (start, end) = l.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg(format!("adam: {what} must be contiguous")))?;
    match s {
        CpuStorage::F32(v) => Ok(&mut v[start..end]),
        _ => candle_core::bail!("adam: {what} must be f32"),
    }
}

/// In place, value by value: `f(a, b)` for each value `a` of the first tensor and `b` of the second
/// (f32, contiguous, of one size), a large tensor in pieces on the thread pool ([`split`]). `what`
/// names the pass and its first tensor in errors.
struct Pairwise<F> {
    what: &'static str,
    f: F,
}

impl<F: Fn(&mut f32, f32) + Send + Sync> InplaceOp2 for Pairwise<F> {
    fn name(&self) -> &'static str {
        self.what
    }

    fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<()> {
        let a = f32_slice_mut(s1, l1, self.what)?;
        let b = contiguous(s2, l2, "adam: the gradient")?;
        if a.len() != b.len() {
            candle_core::bail!("adam: {} of {} values, gradient of {}", self.what, a.len(), b.len());
        }
        split(a, |at, a| {
            for (a, &b) in a.iter_mut().zip(&b[at..]) {
                (self.f)(a, b);
            }
        });
        Ok(())
    }
}

/// In place: p ← p − lr·m / (√(v / bc2) + eps), `lr` already divided by the first bias correction.
struct Update {
    lr: f32,
    bc2: f32,
    eps: f32,
}

impl InplaceOp3 for Update {
    fn name(&self) -> &'static str {
        "adam-update"
    }

    fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> candle_core::Result<()> {
        let p = f32_slice_mut(s1, l1, "the parameter")?;
        let (m, v) = (contiguous(s2, l2, "adam: the first moment")?, contiguous(s3, l3, "adam: the second moment")?);
        if m.len() != p.len() || v.len() != p.len() {
            candle_core::bail!("adam: parameter of {} values, moments of {} and {}", p.len(), m.len(), v.len());
        }
        let (lr, bc2, eps) = (self.lr, self.bc2, self.eps);
        split(p, |at, p| {
            for ((p, m), v) in p.iter_mut().zip(&m[at..]).zip(&v[at..]) {
                *p -= lr * m / ((v / bc2).sqrt() + eps);
            }
        });
        Ok(())
    }
}

/// `f` of the values of a contiguous f32 CPU tensor (None: another device, type or layout).
fn with_cpu_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
    let (storage, layout) = t.storage_and_layout();
    let candle_core::Storage::Cpu(s) = &*storage else { return None };
    contiguous(s, layout, "").ok().map(f)
}

/// Σx² in f64, a large slice in pieces on the thread pool (summed in piece order: the result does
/// not depend on the thread count).
fn squares(values: &[f32]) -> f64 {
    use rayon::prelude::*;
    // Eight sums side by side (vector lanes), each over at most PIECE / 8 values.
    let piece = |p: &[f32]| {
        let mut lanes = [0f32; 8];
        let rows = p.chunks_exact(8);
        let rest: f64 = rows.remainder().iter().map(|&x| f64::from(x * x)).sum();
        for row in rows {
            for (l, x) in lanes.iter_mut().zip(row) {
                *l += x * x;
            }
        }
        rest + lanes.iter().map(|&l| f64::from(l)).sum::<f64>()
    };
    if values.len() <= PIECE {
        piece(values)
    } else {
        values.par_chunks(PIECE).map(piece).collect::<Vec<_>>().into_iter().sum()
    }
}

/// Parameters and optimizer moments at some step.
pub struct Snapshot {
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: usize,
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The in-place update and the composed one take the same steps (with clipping, from zero
    /// moments and after restoring a snapshot), for a small variable and for one large enough to be
    /// updated in pieces on the thread pool (not a whole number of pieces).
    #[test]
    fn the_fused_update_matches_the_composed_one() {
        for shape in [(37, 5), (3, 70_001)] {
            fused_matches_composed(shape);
        }
    }

    /// The in-place sum of two stores and the norm's one pass agree with candle's composed ops,
    /// for a small gradient and one summed in pieces; a variable only the second store has is
    /// taken over.
    #[test]
    fn the_in_place_gradient_sum_and_norm_match_the_composed_ones() {
        let dev = Device::Cpu;
        let big = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 70_001), &dev).unwrap()).unwrap();
        let small = Var::from_tensor(&Tensor::randn(0f32, 1.0, (4, 5), &dev).unwrap()).unwrap();
        let adam = Adam::new(vec![("big".into(), big.clone()), ("small".into(), small.clone())]).unwrap();
        let store = |w: f64, with_small: bool| {
            let mut l = (big.as_tensor().sqr().unwrap() * w).unwrap().sum_all().unwrap();
            if with_small {
                l = (l + small.as_tensor().sum_all().unwrap()).unwrap();
            }
            l.backward().unwrap()
        };
        let (mut sum, other) = (store(1.0, false), store(0.5, true));
        adam.accumulate(&mut sum, &other).unwrap();
        let want = (big.as_tensor() * 3.0).unwrap();
        let d = (sum.get(big.as_tensor()).unwrap() - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-5, "sum differs by {d}");
        assert_eq!(sum.get(small.as_tensor()).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 20.0);
        let composed = (want.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() as f64 + 20.0).sqrt();
        let norm = adam.grad_norm(&sum).unwrap();
        assert!((norm - composed).abs() < 1e-4 * composed, "norm {norm}, composed {composed}");
    }

    fn fused_matches_composed(shape: (usize, usize)) {
        assert!(shape.0 * shape.1 <= PIECE || (shape.0 * shape.1) % PIECE != 0);
        let dev = Device::Cpu;
        let init = Tensor::randn(0f32, 1.0, shape, &dev).unwrap();
        let make = |fused: bool| {
            let var = Var::from_tensor(&init.copy().unwrap()).unwrap();
            let mut adam = Adam::new(vec![("w".to_string(), var.clone())]).unwrap();
            adam.fused = fused;
            (var, adam)
        };
        let ((va, mut a), (vb, mut b)) = (make(true), make(false));
        let snap = (a.snapshot().unwrap(), b.snapshot().unwrap());
        for round in 0..2 {
            for step in 0..4 {
                // A linear loss: both variables get the same gradient, each value of magnitude
                // 0.5 to 1.5. (A squared error against a random target made gradients near zero,
                // where one rounding apart in the parameter moved the update by 1e-5.)
                let sign = Tensor::randn(0f32, 1.0, shape, &dev).unwrap().ge(0f32).unwrap().to_dtype(candle_core::DType::F32).unwrap().affine(2.0, -1.0).unwrap();
                let slope = (sign * Tensor::rand(0.5f32, 1.5, shape, &dev).unwrap()).unwrap();
                let mut grads = Vec::new();
                for v in [&va, &vb] {
                    let loss = (v.as_tensor() * &slope).unwrap().sum_all().unwrap();
                    grads.push(loss.backward().unwrap());
                }
                let scale = if step % 2 == 0 { 1.0 } else { 0.3 };
                a.step(&grads[0], 0.05, scale).unwrap();
                b.step(&grads[1], 0.05, scale).unwrap();
                let d = (va.as_tensor() - vb.as_tensor()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(d < 1e-5, "round {round} step {step}: parameters differ by {d}");
                let moved = (va.as_tensor() - &init).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(moved > 1e-3, "the update moved nothing");
            }
            a.restore(&snap.0).unwrap();
            b.restore(&snap.1).unwrap();
            let back = (va.as_tensor() - &init).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert_eq!(back, 0.0, "restore after in-place updates");
        }
    }
}
