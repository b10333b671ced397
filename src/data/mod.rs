//! Episodes and datasets: the tasks (MJCF models, rewards, true states), the simulator that
//! renders them, episodes, their MCAP files and the dataset directories collect and import write.

pub mod dataset;
pub mod episode;
pub mod export;
pub mod import;
pub mod inspect;
pub mod mcap_file;
pub mod proto;
pub mod sim;
pub mod task;
pub mod two_frames;
