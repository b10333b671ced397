//! CPU kernels: the encoder's convolutions and fully connected layers as candle custom ops
//! ([`conv`]), their AVX-512 direct convolutions (`direct`), the GEMM wrapper ([`gemm`]), and
//! for the dense MLP a vectorised sigmoid ([`sigmoid`]) and the register-tiled product of its
//! full-batch gradient ([`dense`]).

pub mod conv;
pub mod dense;
mod direct;
pub mod gemm;
pub mod sigmoid;
