//! Frequency (positional) encoding, NeRF style: [x, sin(2^k x), cos(2^k x)] for k < n_freqs.

use candle_core::Tensor;

use crate::error::Result;

/// Channels of the encoding of a `c`-channel input with `n_freqs` frequencies.
pub fn encoded_dim(c: usize, n_freqs: usize) -> usize {
    c + 2 * c * n_freqs
}

/// x: (N, C) -> (N, C + 2·C·n_freqs). The input is included.
pub fn positional_encoding(x: &Tensor, n_freqs: usize) -> Result<Tensor> {
    if n_freqs == 0 {
        return Ok(x.clone());
    }
    let (n, c) = x.dims2()?;
    let freqs: Vec<f32> = (0..n_freqs).map(|k| 2f32.powi(k as i32)).collect();
    let f = Tensor::from_vec(freqs, (1, n_freqs, 1), x.device())?;
    let xf = x.unsqueeze(1)?.broadcast_mul(&f)?; // (N, F, C)
    let enc = Tensor::cat(&[xf.sin()?, xf.cos()?], 2)?.reshape((n, 2 * n_freqs * c))?;
    Ok(Tensor::cat(&[x.clone(), enc], 1)?)
}
