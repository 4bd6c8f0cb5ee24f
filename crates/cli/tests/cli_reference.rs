//! `docs/cli.md` is the command-line reference generated from the clap definitions: the test
//! fails, naming the command that regenerates it, when the file and the generated text differ.

use std::path::Path;

#[test]
fn docs_cli_md_is_the_generated_reference() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/cli.md");
    let generated = lilad_cli::reference_markdown();
    let on_disk = std::fs::read_to_string(&path).unwrap_or_default();
    if on_disk == generated {
        return;
    }
    // The first line that differs, so the message shows what went stale.
    let (line, (ours, theirs)) = generated
        .lines()
        .map(Some)
        .chain(std::iter::repeat(None))
        .zip(on_disk.lines().map(Some).chain(std::iter::repeat(None)))
        .take_while(|pair| *pair != (None, None))
        .enumerate()
        .find(|(_, (a, b))| a != b)
        .map_or((0, (None, None)), |(i, pair)| (i + 1, pair));
    panic!(
        "docs/cli.md differs from the reference generated from the clap definitions \
         (first at line {line}:\n  generated: {ours:?}\n  docs/cli.md: {theirs:?})\n\
         regenerate it from the workspace root with\n  {}",
        lilad_cli::REGENERATE_REFERENCE
    );
}
