//! (to be written)

#[derive(clap::Args)]
pub struct LabelsArgs {}

pub fn run_labels(_a: LabelsArgs) -> anyhow::Result<()> {
    anyhow::bail!("`exporter labels` is not implemented yet")
}
