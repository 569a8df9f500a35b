//! Settings structs that are at once the flags, the TOML keys and the defaults (CleanRL's
//! `Args`): a field's `#[arg(default_value_t = …)]` is its one default, read back here.

use clap::parser::ValueSource;
use clap::{ArgMatches, Args, Command, FromArgMatches};

/// `T` with every setting at its default: `T`'s flags parsed from an empty command line.
///
/// Panics only if a field of `T` has no default, which every settings struct's tests catch.
pub fn defaults<T: Args + FromArgMatches>() -> T {
    let command = T::augment_args(Command::new("defaults").no_binary_name(true));
    let matches = command.try_get_matches_from(std::iter::empty::<&str>()).unwrap_or_else(|e| {
        panic!("a settings struct has a field without a default: {e}");
    });
    T::from_arg_matches(&matches).unwrap_or_else(|e| panic!("the defaults of a settings struct do not parse: {e}"))
}

/// The ids (the TOML keys) of `T`'s settings given on the command line that `matches` parsed,
/// not left at a default (argument groups and other structs' flags left out).
pub fn given<T: Args>(matches: &ArgMatches) -> Vec<String> {
    let command = T::augment_args(Command::new("settings"));
    command
        .get_arguments()
        .map(|a| a.get_id().as_str())
        .filter(|id| matches.try_contains_id(id).unwrap_or(false) && matches.value_source(id) == Some(ValueSource::CommandLine))
        .map(str::to_string)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(clap::Parser, Debug, PartialEq)]
    struct Example {
        #[arg(long, default_value_t = 3)]
        groups: usize,
        #[arg(long, default_value_t = 0.5)]
        temperature: f32,
    }

    #[test]
    fn defaults_come_from_the_attributes_and_given_lists_only_what_was_typed() {
        assert_eq!(defaults::<Example>(), Example { groups: 3, temperature: 0.5 });
        let command = Example::augment_args(Command::new("x"));
        let matches = command.try_get_matches_from(["x", "--temperature", "2"]).unwrap();
        assert_eq!(given::<Example>(&matches), vec!["temperature".to_string()]);
    }
}
