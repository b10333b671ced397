//! CPU kernels: the encoder's convolutions and fully connected layers as candle custom ops
//! ([`conv`]), their AVX-512 direct convolutions ([`direct`]), and the GEMM wrapper ([`gemm`]).

pub mod conv;
mod direct;
pub mod gemm;
