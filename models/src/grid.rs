//! Multilinear lookups into 2-D and 3-D feature grids, the inner loop of the plane field.
//!
//! [`lookup`] reads a grid `(R_0·R_1[·R_2], C)` (row-major over its axes) at two or three columns
//! of a coordinate tensor `(N, D)` whose values lie in [−1, 1] (clamped at the border, where the
//! coordinate gradient is zero): bilinearly for a plane, trilinearly for a volume. On the CPU it
//! is one fused candle op with a hand-written backward (gradients for the grid and for the
//! coordinates, so scene flow learns through warped lookups); elsewhere it is composed from
//! generic tensor ops ([`lookup_generic`], also the reference the fused op is tested against).
//! Composed, a lookup costs about fifteen tensor ops and a grid-sized zero fill per call; fused,
//! one pass over the points each way.
//!
//! A grid read several times in one step (the frame volume: by the centre and kernel renders and
//! the scene-flow warp to the neighbouring times) would still get a grid-sized gradient per read,
//! which candle then adds up, each sum a new grid-sized tensor. Under [`backward`] the reads of a
//! grid *variable* scatter into one buffer per grid instead, which becomes the variable's gradient
//! in the store.

use std::cell::RefCell;

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Shape, Storage, Tensor};

use crate::error::{Error, Result};

/// The most axes a grid may have (a volume).
const MAX_AXES: usize = 3;

/// Cell index and fraction of coordinate `u` ∈ [−1, 1] on `r` grid points, and whether `u` was
/// inside the grid (the gradient passes only there, as through a clamp).
#[inline]
fn cell(u: f32, r: usize) -> (usize, f32, bool) {
    let hi = (r - 1) as f32 - 1e-4;
    let g = (u + 1.0) * 0.5 * (r - 1) as f32;
    let inside = (0.0..=hi).contains(&g);
    let g = g.clamp(0.0, hi);
    let i = g.floor();
    (i as usize, g - i, inside)
}

/// The cell of one point: its first corner's row and, per axis, the fraction and whether the point
/// lies inside the grid along it.
#[derive(Clone, Copy)]
struct Corners {
    base: usize,
    frac: [f32; MAX_AXES],
    inside: [bool; MAX_AXES],
}

/// Which coordinate columns a lookup reads and the grid's size along each: axis `k` of the grid is
/// column `cols[k]` with `res[k]` points, for the first `n` axes.
#[derive(Clone, Copy)]
struct Lookup {
    cols: [usize; MAX_AXES],
    res: [usize; MAX_AXES],
    /// Row stride of each axis (row-major: the last axis is contiguous).
    strides: [usize; MAX_AXES],
    n: usize,
}

impl Lookup {
    fn new(axes: &[(usize, usize)]) -> Result<Self> {
        if !(2..=MAX_AXES).contains(&axes.len()) || axes.iter().any(|&(_, r)| r < 2) {
            return Err(Error::InvalidConfig(format!("grid lookup: 2 or 3 axes of at least 2 points, got {axes:?}")));
        }
        let (mut cols, mut res) = ([0; MAX_AXES], [2; MAX_AXES]);
        for (k, &(c, r)) in axes.iter().enumerate() {
            (cols[k], res[k]) = (c, r);
        }
        let n = axes.len();
        let mut strides = [0; MAX_AXES];
        for k in 0..n {
            strides[k] = res[k + 1..n].iter().product();
        }
        Ok(Self { cols, res, strides, n })
    }

    fn cells(&self) -> usize {
        self.res[..self.n].iter().product()
    }

    fn corners(&self, coords: &[f32], d: usize, p: usize) -> Corners {
        let mut k = Corners { base: 0, frac: [0.0; MAX_AXES], inside: [false; MAX_AXES] };
        for a in 0..self.n {
            let (i, f, inside) = cell(coords[p * d + self.cols[a]], self.res[a]);
            k.base += i * self.strides[a];
            (k.frac[a], k.inside[a]) = (f, inside);
        }
        k
    }

    /// The 2^n corner rows of a cell with their multilinear weights; corner `m` takes the upper
    /// point along axis `a` where bit `n − 1 − a` of `m` is set.
    fn weighted_rows(&self, k: &Corners) -> impl Iterator<Item = (usize, f32)> + '_ {
        let k = *k;
        (0..1usize << self.n).map(move |m| {
            let (mut row, mut w) = (k.base, 1.0);
            for a in 0..self.n {
                if self.upper(m, a) {
                    row += self.strides[a];
                    w *= k.frac[a];
                } else {
                    w *= 1.0 - k.frac[a];
                }
            }
            (row, w)
        })
    }

    /// The derivative of corner `m`'s weight by the fraction along axis `d`.
    fn weight_slope(&self, k: &Corners, m: usize, d: usize) -> f32 {
        let mut w = if self.upper(m, d) { 1.0 } else { -1.0 };
        for a in (0..self.n).filter(|&a| a != d) {
            w *= if self.upper(m, a) { k.frac[a] } else { 1.0 - k.frac[a] };
        }
        w
    }

    fn upper(&self, m: usize, a: usize) -> bool {
        m >> (self.n - 1 - a) & 1 == 1
    }

    /// Adds d loss / d grid of the output gradient `grad` (N, C) at `coords` (N, D) into `out`
    /// (cells · C): each point's gradient scattered back to its corners.
    fn scatter(&self, coords: &[f32], d: usize, grad: &[f32], c: usize, out: &mut [f32]) {
        for (p, g) in grad.chunks_exact(c).enumerate() {
            for (row, wk) in self.weighted_rows(&self.corners(coords, d, p)) {
                for (o, g) in out[row * c..(row + 1) * c].iter_mut().zip(g) {
                    *o += wk * g;
                }
            }
        }
    }
}

/// The f32 values of a contiguous CPU tensor (`what` names it in the error).
pub(crate) fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let (start, end) = l.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg(format!("{what} must be contiguous")))?;
    Ok(&s.as_slice::<f32>()?[start..end])
}

fn dims2(l: &Layout, what: &str) -> candle_core::Result<(usize, usize)> {
    l.shape().dims2().map_err(|_| candle_core::Error::Msg(format!("grid lookup: {what} must be 2-D, got {:?}", l.shape())))
}

impl CustomOp2 for Lookup {
    fn name(&self) -> &'static str {
        "grid-lookup"
    }

    fn cpu_fwd(&self, gs: &CpuStorage, gl: &Layout, cs: &CpuStorage, cl: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        crate::profile::lookup(cl.shape().dims()[0], self.res[..self.n].to_vec(), gl.shape().dims()[1]);
        let start = std::time::Instant::now();
        let grid = contiguous(gs, gl, "grid lookup: the grid")?;
        let coords = contiguous(cs, cl, "grid lookup: the coordinates")?;
        let (_, c) = dims2(gl, "the grid")?;
        let (n, d) = dims2(cl, "the coordinates")?;
        let mut out = vec![0f32; n * c];
        for (p, o) in out.chunks_exact_mut(c).enumerate() {
            for (row, wk) in self.weighted_rows(&self.corners(coords, d, p)) {
                let row = &grid[row * c..(row + 1) * c];
                for (o, g) in o.iter_mut().zip(row) {
                    *o += wk * g;
                }
            }
        }
        crate::profile::since("plane lookup", start);
        Ok((CpuStorage::F32(out), Shape::from((n, c))))
    }

    fn bwd(&self, grid: &Tensor, coords: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        crate::profile::time("plane lookup backward", || {
            let grad = grad.contiguous()?;
            let coords = coords.contiguous()?;
            let g_grid = if grid.is_variable() && sink(self, grid, &coords, &grad)? { None } else { Some(coords.apply_op2_no_bwd(&grad, &GridGrad { op: *self })?) };
            // Coordinates made from constants only (rays through pixel centres at fixed depths)
            // take no gradient: their pass is skipped.
            let g_coords = if coords.track_op() { Some(grid.contiguous()?.apply_op3_no_bwd(&coords, &grad, &CoordGrad { op: *self })?) } else { None };
            Ok((g_grid, g_coords))
        })
    }
}

/// d loss / d grid: the output gradient scattered back to the corners.
struct GridGrad {
    op: Lookup,
}

impl CustomOp2 for GridGrad {
    fn name(&self) -> &'static str {
        "grid-lookup-grad-grid"
    }

    fn cpu_fwd(&self, cs: &CpuStorage, cl: &Layout, gs: &CpuStorage, gl: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let coords = contiguous(cs, cl, "grid lookup: the coordinates")?;
        let grad = contiguous(gs, gl, "grid lookup: the gradient")?;
        let (n, d) = dims2(cl, "the coordinates")?;
        let (_, c) = dims2(gl, "the gradient")?;
        let cells = self.op.cells();
        let mut out = vec![0f32; cells * c];
        self.op.scatter(coords, d, &grad[..n * c], c, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((cells, c))))
    }
}

/// d loss / d coordinates: through the multilinear fractions, zero outside the grid and in the
/// columns the lookup does not read.
struct CoordGrad {
    op: Lookup,
}

impl CustomOp3 for CoordGrad {
    fn name(&self) -> &'static str {
        "grid-lookup-grad-coords"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let grid = contiguous(s1, l1, "grid lookup: the grid")?;
        let coords = contiguous(s2, l2, "grid lookup: the coordinates")?;
        let grad = contiguous(s3, l3, "grid lookup: the gradient")?;
        let (_, c) = dims2(l1, "the grid")?;
        let (n, d) = dims2(l2, "the coordinates")?;
        let op = &self.op;
        let mut out = vec![0f32; n * d];
        for p in 0..n {
            let k = op.corners(coords, d, p);
            let g = &grad[p * c..(p + 1) * c];
            // d output / d fraction_a = Σ_corners ±(the other axes' weights) · corner value.
            let mut dfrac = [0f32; MAX_AXES];
            for (m, (row, _)) in op.weighted_rows(&k).enumerate() {
                let v = &grid[row * c..(row + 1) * c];
                let gv: f32 = g.iter().zip(v).map(|(g, v)| g * v).sum();
                for (a, df) in dfrac.iter_mut().enumerate().take(op.n) {
                    *df += op.weight_slope(&k, m, a) * gv;
                }
            }
            for a in 0..op.n {
                if k.inside[a] {
                    out[p * d + op.cols[a]] += dfrac[a] * 0.5 * (op.res[a] - 1) as f32;
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((n, d))))
    }
}

thread_local! {
    /// The open [`backward`] passes of this thread, innermost last (a pass can run inside another
    /// when the thread pool hands a waiting thread another shard's whole step).
    static SINKS: RefCell<Vec<Vec<(Tensor, Vec<f32>)>>> = const { RefCell::new(Vec::new()) };
}

/// Within a [`backward`] pass, scatters the lookup's grid gradient into that pass's buffer for
/// `grid` (made on its first read): false outside one, or where the tensors are not on the CPU.
fn sink(op: &Lookup, grid: &Tensor, coords: &Tensor, grad: &Tensor) -> candle_core::Result<bool> {
    let (cs, cl) = coords.storage_and_layout();
    let (gs, gl) = grad.storage_and_layout();
    let (Storage::Cpu(cs), Storage::Cpu(gs)) = (&*cs, &*gs) else { return Ok(false) };
    let (coords, grad) = (contiguous(cs, cl, "grid lookup: the coordinates")?, contiguous(gs, gl, "grid lookup: the gradient")?);
    let ((_, d), (_, c)) = (dims2(cl, "the coordinates")?, dims2(gl, "the gradient")?);
    SINKS.with(|s| {
        let mut s = s.borrow_mut();
        let Some(pass) = s.last_mut() else { return Ok(false) };
        let at = match pass.iter().position(|(g, _)| g.id() == grid.id()) {
            Some(i) => i,
            None => {
                pass.push((grid.clone(), vec![0f32; grid.elem_count()]));
                pass.len() - 1
            }
        };
        op.scatter(coords, d, grad, c, &mut pass[at].1);
        Ok(true)
    })
}

/// `loss.backward()`, with each grid variable's lookups scattered into one gradient buffer (module
/// docs); the result is the same store.
pub fn backward(loss: &Tensor) -> Result<GradStore> {
    SINKS.with(|s| s.borrow_mut().push(Vec::new()));
    let store = loss.backward();
    let pass = SINKS.with(|s| s.borrow_mut().pop()).unwrap_or_default();
    let mut store = store?;
    for (grid, values) in pass {
        let g = Tensor::from_vec(values, grid.shape(), grid.device())?;
        // Any other use of the grid (a roughness term) has its own share in the store.
        let total = match store.remove(&grid) {
            Some(other) => (other + g)?,
            None => g,
        };
        store.insert(&grid, total);
    }
    Ok(store)
}

/// Multilinear lookup of `grid` (R_0·R_1[·R_2], C) at the coordinate columns `axes` = [(column,
/// points along it), …] (two for a plane, three for a volume) of `coords` (N, D) ∈ [−1, 1]: (N, C).
pub fn lookup(grid: &Tensor, coords: &Tensor, axes: &[(usize, usize)]) -> Result<Tensor> {
    let op = Lookup::new(axes)?;
    if grid.device().is_cpu() && grid.dtype() == DType::F32 && coords.dtype() == DType::F32 {
        Ok(grid.apply_op2(&coords.contiguous()?, op)?)
    } else {
        lookup_generic(grid, coords, axes)
    }
}

/// [`lookup`] composed from generic tensor ops (any device; the fused op's reference).
pub fn lookup_generic(grid: &Tensor, coords: &Tensor, axes: &[(usize, usize)]) -> Result<Tensor> {
    let op = Lookup::new(axes)?;
    let n = coords.dim(0)?;
    // Per axis: the cell index (a constant) and the fraction, which carries the gradient to the
    // coordinate.
    let mut cells = Vec::new();
    for a in 0..op.n {
        let r = op.res[a];
        let u = coords.narrow(1, op.cols[a], 1)?;
        let g = u.affine(0.5 * (r - 1) as f64, 0.5 * (r - 1) as f64)?.clamp(0f32, (r - 1) as f32 - 1e-4)?;
        let i0 = g.detach().floor()?;
        cells.push(((&g - &i0)?, i0));
    }
    let mut base = cells[0].1.affine(op.strides[0] as f64, 0.0)?;
    for (a, (_, i0)) in cells.iter().enumerate().skip(1) {
        base = (base + i0.affine(op.strides[a] as f64, 0.0)?)?;
    }
    let corners = 1usize << op.n;
    let mut offs = Vec::with_capacity(corners);
    let mut weights = Vec::with_capacity(corners);
    for m in 0..corners {
        let mut off = 0;
        let mut w: Option<Tensor> = None;
        for (a, (f, _)) in cells.iter().enumerate() {
            let wa = if op.upper(m, a) {
                off += op.strides[a];
                f.clone()
            } else {
                f.neg()?.affine(1.0, 1.0)?
            };
            w = Some(match w {
                None => wa,
                Some(w) => (w * wa)?,
            });
        }
        offs.push(off as f32);
        weights.push(w.expect("at least two axes"));
    }
    let offs = Tensor::from_vec(offs, (1, corners), coords.device())?;
    let idx = base.broadcast_add(&offs)?.flatten_all()?.to_dtype(DType::U32)?; // (N·2^n)
    let c = grid.dim(1)?;
    let values = grid.index_select(&idx, 0)?.reshape((n, corners, c))?;
    let w = Tensor::cat(&weights, 1)?; // (N, 2^n)
    Ok(values.broadcast_mul(&w.unsqueeze(2)?)?.sum(1)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Coordinates from constants get no gradient pass (and none in the store); the grid still does.
    #[test]
    fn constant_coordinates_take_no_gradient() {
        let dev = Device::Cpu;
        let grid = Var::from_tensor(&Tensor::randn(0f32, 1.0, (12, 2), &dev).unwrap()).unwrap();
        let coords = Tensor::from_vec(vec![0.1f32, -0.3, 0.5, 0.2], (2, 2), &dev).unwrap();
        let out = lookup(grid.as_tensor(), &coords, &[(0, 4), (1, 3)]).unwrap();
        let g = out.sum_all().unwrap().backward().unwrap();
        assert!(g.get(grid.as_tensor()).is_some());
        assert!(g.get(&coords).is_none());
    }

    /// The fused op and the composed reference agree on values and on both gradients, for a plane
    /// and a volume, including points outside the grid (clamped, no coordinate gradient) and a
    /// column the lookup skips.
    #[test]
    fn fused_lookup_matches_the_composed_reference() {
        let dev = Device::Cpu;
        let (c, n) = (3, 64);
        for axes in [vec![(0, 7), (2, 5)], vec![(2, 4), (0, 7), (3, 3)]] {
            let cells: usize = axes.iter().map(|a| a.1).product();
            let grid = Var::from_tensor(&Tensor::randn(0f32, 1.0, (cells, c), &dev).unwrap()).unwrap();
            let mut cv: Vec<f32> = Tensor::rand(-1.2f32, 1.2, (n, 4), &dev).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            cv[0] = 1.0; // exactly on the far border (clamped; ties at −1 split the gradient in candle)
            cv[4] = -0.9999; // just inside the near border
            let coords = Var::from_tensor(&Tensor::from_vec(cv, (n, 4), &dev).unwrap()).unwrap();
            let upstream = Tensor::randn(0f32, 1.0, (n, c), &dev).unwrap();
            type LookupFn = fn(&Tensor, &Tensor, &[(usize, usize)]) -> Result<Tensor>;
            let run = |f: LookupFn| {
                let out = f(grid.as_tensor(), coords.as_tensor(), &axes).unwrap();
                let loss = (&out * &upstream).unwrap().sum_all().unwrap();
                let g = loss.backward().unwrap();
                let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                (flat(&out), flat(g.get(grid.as_tensor()).unwrap()), flat(g.get(coords.as_tensor()).unwrap()))
            };
            let (o1, gg1, gc1) = run(lookup);
            let (o2, gg2, gc2) = run(lookup_generic);
            for (name, x, y) in [("values", o1, o2), ("grid gradient", gg1, gg2), ("coordinate gradient", gc1, gc2)] {
                let err = x.iter().zip(&y).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                let bad: Vec<usize> = (0..x.len()).filter(|&i| (x[i] - y[i]).abs() > 1e-4).collect();
                assert!(err < 1e-4, "{axes:?} {name}: max difference {err} at {bad:?}");
                assert!(x.iter().any(|v| *v != 0.0), "{axes:?} {name}: all zero");
            }
        }
    }

    /// Under [`backward`] a grid read twice, and also used by another op, gets the same gradient
    /// as from candle's own backward pass (the reads' share through one buffer); a grid computed
    /// from a variable (not one itself) and the coordinates get theirs as before.
    #[test]
    fn one_buffer_per_grid_gives_the_same_gradients() {
        let dev = Device::Cpu;
        let grid = Var::from_tensor(&Tensor::randn(0f32, 1.0, (20, 3), &dev).unwrap()).unwrap();
        let plain = Var::from_tensor(&Tensor::randn(0f32, 1.0, (12, 3), &dev).unwrap()).unwrap();
        let coords = Var::from_tensor(&Tensor::rand(-1f32, 1.0, (50, 3), &dev).unwrap()).unwrap();
        let loss = || {
            let a = lookup(grid.as_tensor(), coords.as_tensor(), &[(0, 4), (1, 5)]).unwrap();
            let b = lookup(grid.as_tensor(), &coords.as_tensor().affine(0.5, 0.1).unwrap(), &[(2, 4), (0, 5)]).unwrap();
            let c = lookup(&(plain.as_tensor() * 2.0).unwrap(), coords.as_tensor(), &[(1, 3), (2, 4)]).unwrap();
            let rough = grid.as_tensor().sqr().unwrap().sum_all().unwrap();
            (((a * b).unwrap() + c).unwrap().sqr().unwrap().sum_all().unwrap() + rough).unwrap()
        };
        let flat = |g: &GradStore, t: &Tensor| g.get(t).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (reference, pooled) = (loss().backward().unwrap(), backward(&loss()).unwrap());
        for (name, t) in [("grid", grid.as_tensor()), ("derived grid", plain.as_tensor()), ("coordinates", coords.as_tensor())] {
            let (x, y) = (flat(&reference, t), flat(&pooled, t));
            let err = x.iter().zip(&y).map(|(a, b)| (a - b).abs() / (1.0 + a.abs())).fold(0f32, f32::max);
            assert!(err < 1e-5 && x.iter().any(|v| *v != 0.0), "{name}: relative difference {err}");
        }
        SINKS.with(|s| assert!(s.borrow().is_empty(), "the pass's buffers outlived it"));
    }

    /// A volume lookup at a grid point returns that point's row (row-major over the axes), and
    /// halfway between two time layers their mean.
    #[test]
    fn volume_lookup_reads_row_major_cells() {
        let dev = Device::Cpu;
        let res = [3, 2, 4];
        let cells = res.iter().product::<usize>();
        let grid = Tensor::arange(0f32, cells as f32, &dev).unwrap().reshape((cells, 1)).unwrap();
        let at = |i: usize, r: usize| 2.0 * i as f32 / (r - 1) as f32 - 1.0;
        // x index 2, y index 1, t index 1 → row (2·2 + 1)·4 + 1 = 21; t halfway 1 → 2: 21.5.
        let coords = Tensor::new(&[[at(2, 3), at(1, 2), at(1, 4)], [at(2, 3), at(1, 2), 0.5 * (at(1, 4) + at(2, 4))]], &dev).unwrap();
        let out: Vec<f32> = lookup(&grid, &coords, &[(0, 3), (1, 2), (2, 4)]).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        // (x and y sit on the far border, clamped 1e-4 of a cell inside it.)
        assert!((out[0] - 21.0).abs() < 1e-2 && (out[1] - 21.5).abs() < 1e-2, "{out:?}");
        assert!(lookup(&grid, &coords, &[(0, 3)]).is_err(), "one axis is not a grid");
    }
}
