//! The test excerpt of a generated document (`docs/accuracy.md`, `docs/validation.md`): a
//! part, between two markers, that the generator writes from the repository's own test data and
//! that `cargo test` regenerates and compares exactly, so that the document stays what its
//! command makes (the computations are deterministic).

/// The line before the excerpt.
pub const EXCERPT_START: &str = "<!-- test-excerpt:start -->\n";
/// The line after it.
pub const EXCERPT_END: &str = "<!-- test-excerpt:end -->\n";

/// The excerpt between its markers, as the generator writes it into the document.
pub fn marked(excerpt: &str) -> String {
    format!("{EXCERPT_START}{excerpt}{EXCERPT_END}")
}

/// The excerpt a document holds; `None` without both markers in order.
pub fn committed(doc: &str) -> Option<&str> {
    let start = doc.find(EXCERPT_START)? + EXCERPT_START.len();
    let end = start + doc[start..].find(EXCERPT_END)?;
    Some(&doc[start..end])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_excerpt_is_what_sits_between_the_markers() {
        let doc = format!("# Title\n\n{}\nafter\n", marked("| a |\n"));
        assert_eq!(committed(&doc), Some("| a |\n"));
        assert_eq!(committed("no markers"), None);
        assert_eq!(committed(&format!("{EXCERPT_END}{EXCERPT_START}")), None);
    }
}
