//! Which stages make a pipeline's datasets: its own module, so that the stages reading it do
//! not take every other stage into their code hash.

use anyhow::{Result, bail};

use crate::stage::PipelineFile;

/// Where a pipeline's episodes come from: `[collect]` (simulated: stages `collect_train`,
/// `collect_test`) or `[import]` (recorded logs: `import_train`, `import_test`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DataStages {
    Collect,
    Import,
}

impl DataStages {
    pub fn of(file: &PipelineFile) -> Result<DataStages> {
        match (file.has("collect"), file.has("import")) {
            (true, false) => Ok(DataStages::Collect),
            (false, true) => Ok(DataStages::Import),
            (true, true) => {
                bail!("a pipeline has [collect] (simulated episodes) or [import] (recorded logs), not both")
            }
            (false, false) => bail!("a pipeline needs [collect] (simulated episodes) or [import] (recorded logs)"),
        }
    }
}
