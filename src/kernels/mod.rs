//! CPU kernels: the encoder's convolutions and fully connected layers as candle custom ops
//! ([`conv`]), their AVX-512 direct convolutions (`direct`), the GEMM wrapper ([`gemm`]) and a
//! vectorised sigmoid ([`sigmoid`]) for the dense MLP.

pub mod conv;
mod direct;
pub mod gemm;
pub mod sigmoid;
