//! Bilinear lookups into 2-D feature grids, the inner loop of the plane field.
//!
//! [`lookup`] reads a grid `(Ra·Rb, C)` at two columns `a`, `b` of a coordinate tensor `(N, D)`
//! whose values lie in [−1, 1] (clamped at the border, where the coordinate gradient is zero). On
//! the CPU it is one fused candle op with a hand-written backward (gradients for the grid and for
//! the coordinates, so scene flow learns through warped lookups); elsewhere it is composed from
//! generic tensor ops ([`lookup_generic`], also the reference the fused op is tested against).
//! Composed, a lookup costs about fifteen tensor ops and a grid-sized zero fill per call; fused,
//! one pass over the points each way.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor};

use crate::error::Result;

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

/// The cell of one point: its first corner's row, the fractions along a and b, and whether the
/// point lies inside the grid along each.
#[derive(Clone, Copy)]
struct Corners {
    base: usize,
    fa: f32,
    fb: f32,
    inside_a: bool,
    inside_b: bool,
}

impl Corners {
    /// The four corner rows of the grid, (a0,b0), (a0,b1), (a1,b0), (a1,b1), with their bilinear
    /// weights; `rb` is the grid's size along b.
    fn weighted_rows(&self, rb: usize) -> [(usize, f32); 4] {
        let (fa, fb) = (self.fa, self.fb);
        [
            (self.base, (1.0 - fa) * (1.0 - fb)),
            (self.base + 1, (1.0 - fa) * fb),
            (self.base + rb, fa * (1.0 - fb)),
            (self.base + rb + 1, fa * fb),
        ]
    }
}

#[derive(Clone, Copy)]
struct Lookup {
    a: usize,
    b: usize,
    ra: usize,
    rb: usize,
}

impl Lookup {
    fn corners(&self, coords: &[f32], d: usize, n: usize) -> Corners {
        let (ia, fa, inside_a) = cell(coords[n * d + self.a], self.ra);
        let (ib, fb, inside_b) = cell(coords[n * d + self.b], self.rb);
        Corners { base: ia * self.rb + ib, fa, fb, inside_a, inside_b }
    }
}

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f32]> {
    let (start, end) = l.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg(format!("grid lookup: {what} must be contiguous")))?;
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
        let grid = contiguous(gs, gl, "the grid")?;
        let coords = contiguous(cs, cl, "the coordinates")?;
        let (_, c) = dims2(gl, "the grid")?;
        let (n, d) = dims2(cl, "the coordinates")?;
        let mut out = vec![0f32; n * c];
        for (p, o) in out.chunks_exact_mut(c).enumerate() {
            for (row, wk) in self.corners(coords, d, p).weighted_rows(self.rb) {
                let row = &grid[row * c..(row + 1) * c];
                for (o, g) in o.iter_mut().zip(row) {
                    *o += wk * g;
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((n, c))))
    }

    fn bwd(&self, grid: &Tensor, coords: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (cells, _) = grid.dims2()?;
        let grad = grad.contiguous()?;
        let coords = coords.contiguous()?;
        let g_grid = coords.apply_op2_no_bwd(&grad, &GridGrad { op: *self, cells })?;
        let g_coords = grid.contiguous()?.apply_op3_no_bwd(&coords, &grad, &CoordGrad { op: *self })?;
        Ok((Some(g_grid), Some(g_coords)))
    }
}

/// d loss / d grid: the output gradient scattered back to the four corners.
struct GridGrad {
    op: Lookup,
    cells: usize,
}

impl CustomOp2 for GridGrad {
    fn name(&self) -> &'static str {
        "grid-lookup-grad-grid"
    }

    fn cpu_fwd(&self, cs: &CpuStorage, cl: &Layout, gs: &CpuStorage, gl: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let coords = contiguous(cs, cl, "the coordinates")?;
        let grad = contiguous(gs, gl, "the gradient")?;
        let (n, d) = dims2(cl, "the coordinates")?;
        let (_, c) = dims2(gl, "the gradient")?;
        let mut out = vec![0f32; self.cells * c];
        for p in 0..n {
            let g = &grad[p * c..(p + 1) * c];
            for (row, wk) in self.op.corners(coords, d, p).weighted_rows(self.op.rb) {
                let row = &mut out[row * c..(row + 1) * c];
                for (o, g) in row.iter_mut().zip(g) {
                    *o += wk * g;
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((self.cells, c))))
    }
}

/// d loss / d coordinates: through the bilinear fractions, zero outside the grid and in the
/// columns the lookup does not read.
struct CoordGrad {
    op: Lookup,
}

impl CustomOp3 for CoordGrad {
    fn name(&self) -> &'static str {
        "grid-lookup-grad-coords"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let grid = contiguous(s1, l1, "the grid")?;
        let coords = contiguous(s2, l2, "the coordinates")?;
        let grad = contiguous(s3, l3, "the gradient")?;
        let (_, c) = dims2(l1, "the grid")?;
        let (n, d) = dims2(l2, "the coordinates")?;
        let Lookup { a, b, ra, rb } = self.op;
        let (sa, sb) = (0.5 * (ra - 1) as f32, 0.5 * (rb - 1) as f32);
        let mut out = vec![0f32; n * d];
        for p in 0..n {
            let k = self.op.corners(coords, d, p);
            let row = |off: usize| &grid[(k.base + off) * c..(k.base + off + 1) * c];
            let (v00, v01, v10, v11) = (row(0), row(1), row(rb), row(rb + 1));
            let g = &grad[p * c..(p + 1) * c];
            let (mut da, mut db) = (0f32, 0f32);
            for j in 0..c {
                da += g[j] * ((1.0 - k.fb) * (v10[j] - v00[j]) + k.fb * (v11[j] - v01[j]));
                db += g[j] * ((1.0 - k.fa) * (v01[j] - v00[j]) + k.fa * (v11[j] - v10[j]));
            }
            if k.inside_a {
                out[p * d + a] += da * sa;
            }
            if k.inside_b {
                out[p * d + b] += db * sb;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((n, d))))
    }
}

/// Bilinear lookup of `grid` (Ra·Rb, C) at columns `a`, `b` of `coords` (N, D) ∈ [−1, 1]: (N, C).
pub fn lookup(grid: &Tensor, coords: &Tensor, (a, ra): (usize, usize), (b, rb): (usize, usize)) -> Result<Tensor> {
    if grid.device().is_cpu() && grid.dtype() == DType::F32 && coords.dtype() == DType::F32 {
        Ok(grid.apply_op2(&coords.contiguous()?, Lookup { a, b, ra, rb })?)
    } else {
        lookup_generic(grid, coords, (a, ra), (b, rb))
    }
}

/// [`lookup`] composed from generic tensor ops (any device; the fused op's reference).
pub fn lookup_generic(grid: &Tensor, coords: &Tensor, (a, ra): (usize, usize), (b, rb): (usize, usize)) -> Result<Tensor> {
    let (ua, ub) = (coords.narrow(1, a, 1)?, coords.narrow(1, b, 1)?);
    let n = ua.dim(0)?;
    let cell = |u: &Tensor, r: usize| -> Result<(Tensor, Tensor)> {
        // Grid coordinate in [0, r−1]; the cell index is a constant, the fraction carries the
        // gradient to the coordinate.
        let g = u.affine(0.5 * (r - 1) as f64, 0.5 * (r - 1) as f64)?.clamp(0f32, (r - 1) as f32 - 1e-4)?;
        let i0 = g.detach().floor()?;
        let frac = (g - &i0)?;
        Ok((i0, frac))
    };
    let (ia, fa) = cell(&ua, ra)?;
    let (ib, fb) = cell(&ub, rb)?;
    let base = (ia.affine(rb as f64, 0.0)? + ib)?; // (N, 1)
    let offs = Tensor::from_vec(vec![0f32, 1.0, rb as f32, rb as f32 + 1.0], (1, 4), ua.device())?;
    let idx = base.broadcast_add(&offs)?.flatten_all()?.to_dtype(DType::U32)?; // (N·4)
    let c = grid.dim(1)?;
    let corners = grid.index_select(&idx, 0)?.reshape((n, 4, c))?;
    let one = |f: &Tensor| -> Result<Tensor> { Ok(f.neg()?.affine(1.0, 1.0)?) };
    // Corner weights in the order (a0,b0), (a0,b1), (a1,b0), (a1,b1).
    let w = Tensor::cat(&[(one(&fa)? * one(&fb)?)?, (one(&fa)? * &fb)?, (&fa * one(&fb)?)?, (&fa * &fb)?], 1)?; // (N, 4)
    Ok(corners.broadcast_mul(&w.unsqueeze(2)?)?.sum(1)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The fused op and the composed reference agree on values and on both gradients, including
    /// points outside the grid (clamped, no coordinate gradient) and a column the lookup skips.
    #[test]
    fn fused_lookup_matches_the_composed_reference() {
        let dev = Device::Cpu;
        let (ra, rb, c, n) = (7, 5, 3, 64);
        let grid = Var::from_tensor(&Tensor::randn(0f32, 1.0, (ra * rb, c), &dev).unwrap()).unwrap();
        let mut cv: Vec<f32> = Tensor::rand(-1.2f32, 1.2, (n, 3), &dev).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        cv[0] = 1.0; // exactly on the far border (clamped; ties at −1 split the gradient in candle)
        cv[3] = -0.9999; // just inside the near border
        let coords = Var::from_tensor(&Tensor::from_vec(cv, (n, 3), &dev).unwrap()).unwrap();
        let upstream = Tensor::randn(0f32, 1.0, (n, c), &dev).unwrap();
        type LookupFn = fn(&Tensor, &Tensor, (usize, usize), (usize, usize)) -> Result<Tensor>;
        let run = |f: LookupFn| {
            let out = f(grid.as_tensor(), coords.as_tensor(), (0, ra), (2, rb)).unwrap();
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
            assert!(err < 1e-4, "{name}: max difference {err} at {bad:?}");
            assert!(x.iter().any(|v| *v != 0.0), "{name}: all zero");
        }
    }
}
