//! `--env-config KEY=VALUE`: options for the envs that take any (the SVL Simulator's address,
//! its camera folder, …). Kept as strings until the env reads them, so that one flag serves
//! every env and each env names the keys it knows when it refuses one.

use std::collections::BTreeMap;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::EnvError;

/// The options given for one env, by key. In a TOML config it is a table of strings
/// (`[env_config]` with `url = "ws://sim:8181/"`).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct EnvConfig(BTreeMap<String, String>);

/// One `KEY=VALUE` from the command line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EnvOption {
    pub key: String,
    pub value: String,
}

impl FromStr for EnvOption {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.split_once('=') {
            Some((k, v)) if !k.trim().is_empty() => Ok(Self { key: k.trim().to_string(), value: v.trim().to_string() }),
            _ => Err(format!("'{s}' is not KEY=VALUE")),
        }
    }
}

impl EnvConfig {
    /// The command line's options; a key given twice is an error, as a silent last-wins would
    /// hide a typo in a long command.
    pub fn from_options(options: &[EnvOption]) -> Result<Self, String> {
        let mut map = BTreeMap::new();
        for o in options {
            if map.insert(o.key.clone(), o.value.clone()).is_some() {
                return Err(format!("--env-config {} is given twice", o.key));
            }
        }
        Ok(Self(map))
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    pub fn iter(&self) -> impl Iterator<Item = (&str, &str)> {
        self.0.iter().map(|(k, v)| (k.as_str(), v.as_str()))
    }

    /// The value of `key`, and these options without it.
    pub fn without(&self, key: &str) -> (Option<String>, EnvConfig) {
        let mut rest = self.clone();
        let value = rest.0.remove(key);
        (value, rest)
    }

    /// `other`'s keys over these.
    pub fn merged(&self, other: &EnvConfig) -> EnvConfig {
        let mut out = self.clone();
        out.0.extend(other.0.iter().map(|(k, v)| (k.clone(), v.clone())));
        out
    }

    /// A reader for `env`, which knows `keys`: every key it takes must be one of them, and
    /// [`Reader::finish`] refuses whatever is left.
    pub fn reader(&self, env: &'static str, keys: &'static [&'static str]) -> Reader<'_> {
        Reader { env, keys, config: self, taken: Vec::new() }
    }

    /// For an env that takes no options.
    pub fn expect_none(&self, env: &'static str) -> Result<(), EnvError> {
        self.reader(env, &[]).finish()
    }
}

pub struct Reader<'a> {
    env: &'static str,
    keys: &'static [&'static str],
    config: &'a EnvConfig,
    taken: Vec<&'static str>,
}

impl Reader<'_> {
    /// The value of `key` parsed as `T`, or `default` when it is not given.
    pub fn get<T: FromStr>(&mut self, key: &'static str, default: T) -> Result<T, EnvError>
    where
        T::Err: std::fmt::Display,
    {
        debug_assert!(self.keys.contains(&key), "{key} is not declared for {}", self.env);
        self.taken.push(key);
        match self.config.0.get(key) {
            None => Ok(default),
            Some(v) => v.parse().map_err(|e: T::Err| EnvError::Option {
                env: self.env,
                key: key.to_string(),
                message: format!("'{v}': {e}"),
            }),
        }
    }

    pub fn finish(self) -> Result<(), EnvError> {
        match self.config.0.keys().find(|k| !self.taken.contains(&k.as_str())) {
            None => Ok(()),
            Some(k) => Err(EnvError::Option {
                env: self.env,
                key: k.clone(),
                message: if self.keys.is_empty() {
                    "this env takes no --env-config options".to_string()
                } else {
                    format!("unknown option; valid keys: {}", self.keys.join(", "))
                },
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(pairs: &[&str]) -> EnvConfig {
        let opts: Vec<EnvOption> = pairs.iter().map(|p| p.parse().unwrap()).collect();
        EnvConfig::from_options(&opts).unwrap()
    }

    #[test]
    fn options_parse_default_and_name_what_is_wrong() {
        assert!("novalue".parse::<EnvOption>().is_err());
        assert!("=x".parse::<EnvOption>().is_err());
        assert_eq!("url=ws://a:1/?b=c".parse::<EnvOption>().unwrap().value, "ws://a:1/?b=c");
        let twice = [EnvOption::from_str("a=1").unwrap(), EnvOption::from_str("a=2").unwrap()];
        assert!(EnvConfig::from_options(&twice).unwrap_err().contains("twice"));

        let c = config(&["time_step=0.05"]);
        let mut r = c.reader("e", &["time_step", "port"]);
        assert_eq!(r.get("time_step", 0.1).unwrap(), 0.05);
        assert_eq!(r.get("port", 8181u16).unwrap(), 8181);
        r.finish().unwrap();

        let c = config(&["time_step=fast", "colour=red"]);
        let err = c.reader("e", &["time_step"]).get("time_step", 0.1).unwrap_err().to_string();
        assert!(err.contains("time_step") && err.contains("fast"), "{err}");
        let mut r = c.reader("e", &["time_step"]);
        let _ = r.get("time_step", 0.1);
        let err = r.finish().unwrap_err().to_string();
        assert!(err.contains("colour") && err.contains("time_step"), "{err}");
        assert!(c.expect_none("hopper-v3").unwrap_err().to_string().contains("takes no"));
    }

    #[test]
    fn a_table_of_strings_round_trips_and_flags_override_the_file() {
        let c = config(&["url=ws://x:8181/", "goal=90,3.5"]);
        let t = serde_json::to_string(&c).unwrap();
        assert_eq!(t, r#"{"goal":"90,3.5","url":"ws://x:8181/"}"#, "a plain table of strings");
        assert_eq!(serde_json::from_str::<EnvConfig>(&t).unwrap(), c);
        let merged = c.merged(&config(&["url=ws://y:8181/"]));
        assert_eq!(merged.iter().collect::<Vec<_>>(), [("goal", "90,3.5"), ("url", "ws://y:8181/")]);
    }
}
