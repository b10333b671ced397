//! The learned parts: the encoder (the paper's network), the robotic priors it is trained
//! with, Adam, and the dense MLP (the probe's regressor).

pub mod adam;
pub mod encoder;
pub mod mlp;
pub mod priors;
