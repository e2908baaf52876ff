//! The `terramesh` command-line tool.

fn main() -> anyhow::Result<()> {
    Ok(())
}
