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
    parse_named_or_alias(s, what, all, name, &[])
}

/// As [`parse_named`], with other spellings accepted for some members (`aliases`: spelling,
/// member); the error lists the names, then the aliases with what they stand for:
/// `unknown WHAT "s"; known: a, b, c (also: x = a)`.
pub fn parse_named_or_alias<T: Copy>(
    s: &str,
    what: &str,
    all: &[T],
    name: impl Fn(T) -> &'static str,
    aliases: &[(&str, T)],
) -> Result<T, String> {
    let s = s.trim();
    all.iter()
        .copied()
        .find(|&v| name(v).eq_ignore_ascii_case(s))
        .or_else(|| {
            aliases
                .iter()
                .find(|(a, _)| a.eq_ignore_ascii_case(s))
                .map(|&(_, v)| v)
        })
        .ok_or_else(|| {
            let known: Vec<&str> = all.iter().map(|&v| name(v)).collect();
            let mut e = format!("unknown {what} {s:?}; known: {}", known.join(", "));
            if !aliases.is_empty() {
                let also: Vec<String> = aliases
                    .iter()
                    .map(|&(a, v)| format!("{a} = {}", name(v)))
                    .collect();
                e.push_str(&format!(" (also: {})", also.join(", ")));
            }
            e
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

    #[test]
    fn an_alias_stands_for_its_member_and_the_error_lists_it_after_the_names() {
        let all = [1u8, 2];
        let name = |v: u8| if v == 1 { "one" } else { "two" };
        let aliases = [("uno", 1u8)];
        assert_eq!(
            parse_named_or_alias("UNO", "number", &all, name, &aliases),
            Ok(1)
        );
        assert_eq!(
            parse_named_or_alias("two", "number", &all, name, &aliases),
            Ok(2)
        );
        assert_eq!(
            parse_named_or_alias("tres", "number", &all, name, &aliases),
            Err("unknown number \"tres\"; known: one, two (also: uno = one)".to_string())
        );
    }
}
