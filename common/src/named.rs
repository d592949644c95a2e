//! Parsing the plain choices of the command lines and configurations (waiting strategy,
//! transport, mode, …) by their lower-case names, with one error shape for all.

/// The member of `all` whose `name` is `s` (case-insensitive, surrounding blanks ignored);
/// otherwise `unknown WHAT "s"; known: a, b, c`.
pub fn parse_named<T: Copy>(
    s: &str,
    what: &str,
    all: &[T],
    name: impl Fn(T) -> &'static str,
) -> Result<T, String> {
    all.iter()
        .copied()
        .find(|&v| name(v).eq_ignore_ascii_case(s.trim()))
        .ok_or_else(|| {
            let known: Vec<&str> = all.iter().map(|&v| name(v)).collect();
            format!("unknown {what} {s:?}; known: {}", known.join(", "))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_name_is_found_whatever_its_case_and_an_unknown_one_lists_the_known() {
        let all = [1u8, 2];
        let name = |v: u8| if v == 1 { "one" } else { "two" };
        assert_eq!(parse_named(" TWO ", "number", &all, name), Ok(2));
        assert_eq!(
            parse_named("three", "number", &all, name),
            Err("unknown number \"three\"; known: one, two".to_string())
        );
    }
}
