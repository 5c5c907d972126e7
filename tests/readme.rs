//! The README's stage table is generated from the registered stage types: it fails here when it is stale.
//! `VOLCANO_BLESS=1 cargo test --test readme` rewrites it.

use std::path::Path;

const BEGIN: &str = "<!-- stages:begin";
const END: &str = "<!-- stages:end -->";

#[test]
fn the_readme_stage_table_is_the_generated_one() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("README.md");
    let text = std::fs::read_to_string(&path).expect("README.md");
    let begin = text.find(BEGIN).expect("the README has the stage table's begin marker");
    let body = begin + text[begin..].find('\n').expect("marker line") + 1;
    let end = text.find(END).expect("the README has the stage table's end marker");
    assert!(end >= body, "the end marker comes after the begin marker");
    let table = volcano_run::stage_table_markdown();
    assert!(table.lines().count() >= 2 + 20, "every stage type is in the table:\n{table}");
    if text[body..end] != table {
        if std::env::var_os("VOLCANO_BLESS").is_some() {
            std::fs::write(&path, format!("{}{table}{}", &text[..body], &text[end..])).expect("write README.md");
        } else {
            panic!(
                "the README's stage table is stale: run `VOLCANO_BLESS=1 cargo test --test readme` (or paste the output \
                 of `volcano stages --markdown`)\n--- README\n{}--- generated\n{table}",
                &text[body..end]
            );
        }
    }
}
