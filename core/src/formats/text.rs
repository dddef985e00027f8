//! The one line tokenizer and number parser behind every text format.
//!
//! All four text formats are "one record a line, N numbers separated by whitespace (or commas)".
//! Keeping the splitting, counting and number checks here means every parser reports a bad
//! value the same way: the 1-based line in the file the user gave us and the field's name.

use super::{Format, FormatError};

/// How a format separates the fields of a line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Separator {
    /// Runs of spaces or tabs (KITTI, TUM).
    Whitespace,
    /// Commas, with optional spaces around them (EuRoC CSV).
    Comma,
}

/// The lines that carry records, with their 1-based line numbers: blank lines are skipped, and
/// so are lines starting with `#` (TUM and EuRoC headers; harmless for KITTI, whose lines are
/// all numbers).
pub(crate) fn record_lines(data: &str) -> impl Iterator<Item = (usize, &str)> {
    data.lines().enumerate().map(|(i, line)| (i + 1, line.trim())).filter(|(_, line)| !is_skipped(line))
}

fn is_skipped(trimmed: &str) -> bool {
    trimmed.is_empty() || trimmed.starts_with('#')
}

/// Split one line and parse its fields as finite numbers, named by `names`.
///
/// The line must have exactly `names.len()` fields, or at least that many when `allow_extra`
/// (EuRoC rows carry velocity and bias columns that driftcast does not use).
pub(crate) fn parse_record<const N: usize>(
    format: Format,
    line_no: usize,
    line: &str,
    separator: Separator,
    names: &[&str; N],
    allow_extra: bool,
) -> Result<[f64; N], FormatError> {
    let fields: Vec<&str> = match separator {
        Separator::Whitespace => line.split_whitespace().collect(),
        Separator::Comma => line.split(',').map(str::trim).collect(),
    };
    let count_ok = if allow_extra { fields.len() >= names.len() } else { fields.len() == names.len() };
    if !count_ok {
        let expected = if allow_extra { format!("at least {}", names.len()) } else { names.len().to_string() };
        // Name the first missing field, or the whole record when there are too many.
        let field = names.get(fields.len()).copied().unwrap_or("line");
        return Err(FormatError::new(
            format,
            Some(line_no),
            field,
            format!("expected {expected} fields ({}), found {}", names.join(" "), fields.len()),
        ));
    }
    let mut values = [0.0; N];
    for ((value, name), text) in values.iter_mut().zip(names).zip(&fields) {
        *value = parse_number(format, line_no, name, text)?;
    }
    Ok(values)
}

/// Parse one finite number (Rust's `f64` syntax, which covers `1`, `-2.5`, `9.04e-12`).
pub(crate) fn parse_number(format: Format, line_no: usize, name: &str, text: &str) -> Result<f64, FormatError> {
    let value: f64 =
        text.parse().map_err(|_| FormatError::new(format, Some(line_no), name, format!("{text:?} is not a number")))?;
    if !value.is_finite() {
        return Err(FormatError::new(format, Some(line_no), name, format!("{text:?} is not a finite number")));
    }
    Ok(value)
}

/// Error unless time `t` (on line `line_no`) is after the previous record's time.
pub(crate) fn require_increasing(
    format: Format,
    line_no: usize,
    field: &str,
    previous: Option<f64>,
    t: f64,
) -> Result<(), FormatError> {
    match previous {
        Some(prev) if t <= prev => Err(FormatError::new(
            format,
            Some(line_no),
            field,
            format!("time {t} is not after the previous record's {prev}"),
        )),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NAMES: [&str; 3] = ["a", "b", "c"];

    #[test]
    fn skips_blank_and_comment_lines_but_keeps_line_numbers() {
        let lines: Vec<_> = record_lines("# header\n\n1 2 3\n  \n4 5 6\n").collect();
        assert_eq!(lines, vec![(3, "1 2 3"), (5, "4 5 6")]);
    }

    #[test]
    fn parses_whitespace_and_comma_records() {
        let ws = parse_record(Format::Tum, 1, "1\t2   3e-1", Separator::Whitespace, &NAMES, false).unwrap();
        assert_eq!(ws, [1.0, 2.0, 0.3]);
        let csv = parse_record(Format::Euroc, 1, "1, 2,3,4", Separator::Comma, &NAMES, true).unwrap();
        assert_eq!(csv, [1.0, 2.0, 3.0]);
    }

    #[test]
    fn field_count_errors_name_the_missing_field() {
        let e = parse_record(Format::Tum, 7, "1 2", Separator::Whitespace, &NAMES, false).unwrap_err();
        assert_eq!((e.line, e.field.as_str()), (Some(7), "c"));
        let e = parse_record(Format::Tum, 8, "1 2 3 4", Separator::Whitespace, &NAMES, false).unwrap_err();
        assert_eq!((e.line, e.field.as_str()), (Some(8), "line"));
        let e = parse_record(Format::Euroc, 9, "1,2", Separator::Comma, &NAMES, true).unwrap_err();
        assert_eq!((e.line, e.field.as_str()), (Some(9), "c"));
    }

    #[test]
    fn non_numbers_and_non_finite_values_are_rejected_by_name() {
        for bad in ["x", "NaN", "inf", "-inf", "1e999", ""] {
            let line = format!("1,{bad},3");
            let e = parse_record(Format::Euroc, 4, &line, Separator::Comma, &NAMES, false).unwrap_err();
            assert_eq!((e.line, e.field.as_str()), (Some(4), "b"), "{bad:?}");
        }
    }
}
