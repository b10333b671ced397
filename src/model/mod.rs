//! The learned parts: the encoder (the paper's network), the robotic priors it is trained
//! with, the optimisers (Adam, Rprop), and the dense MLP (the probe's regressor and NFQ's
//! Q-network).

pub mod adam;
pub mod encoder;
pub mod full_batch;
pub mod mlp;
pub mod priors;
pub mod rprop;
