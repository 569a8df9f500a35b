//! The mix of the clustering buffer, written on:off:expert as the paper does ("112" = ¼ on-policy,
//! ¼ off-policy, ½ expert).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Ratio {
    pub on: u32,
    pub off: u32,
    pub expert: u32,
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("ratio '{0}' must be three digits on:off:expert (e.g. 112, 211, 101) with at least one non-zero")]
pub struct RatioError(String);

impl FromStr for Ratio {
    type Err = RatioError;
    fn from_str(s: &str) -> Result<Self, RatioError> {
        let parts: Vec<u32> = if s.contains(':') {
            s.split(':').map(|p| p.parse().map_err(|_| RatioError(s.into()))).collect::<Result<_, _>>()?
        } else {
            s.chars().map(|c| c.to_digit(10).ok_or_else(|| RatioError(s.into()))).collect::<Result<_, _>>()?
        };
        match parts[..] {
            [on, off, expert] if on > 0 || off > 0 || expert > 0 => Ok(Ratio { on, off, expert }),
            _ => Err(RatioError(s.into())),
        }
    }
}

impl TryFrom<String> for Ratio {
    type Error = RatioError;
    fn try_from(s: String) -> Result<Self, RatioError> {
        s.parse()
    }
}

impl From<Ratio> for String {
    fn from(r: Ratio) -> String {
        r.to_string()
    }
}

impl fmt::Display for Ratio {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.on < 10 && self.off < 10 && self.expert < 10 {
            write!(f, "{}{}{}", self.on, self.off, self.expert)
        } else {
            write!(f, "{}:{}:{}", self.on, self.off, self.expert)
        }
    }
}

impl Ratio {
    /// Members per source for a buffer of `total`: floors, with the remainder going to the last
    /// non-zero source so the parts add up to `total`.
    pub fn split(&self, total: usize) -> (usize, usize, usize) {
        // In u128 so that no flag's size overflows: each floor is at most `total`, so the casts
        // back are exact and the remainder cannot go below zero.
        let w = [self.on, self.off, self.expert].map(u128::from);
        let sum: u128 = w.iter().sum();
        let mut parts = w.map(|x| (total as u128 * x / sum) as usize);
        let rest = total - parts.iter().sum::<usize>();
        if let Some(i) = (0..3).rev().find(|&i| w[i] > 0) {
            parts[i] += rest;
        }
        (parts[0], parts[1], parts[2])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_papers_ratios_and_splits_exactly() {
        let r: Ratio = "112".parse().unwrap();
        assert_eq!(r.split(4096), (1024, 1024, 2048));
        assert_eq!("211".parse::<Ratio>().unwrap().split(4096), (2048, 1024, 1024));
        assert_eq!("134".parse::<Ratio>().unwrap().split(2048), (256, 768, 1024));
        assert_eq!("100".parse::<Ratio>().unwrap().split(4096), (4096, 0, 0));
        assert_eq!("011".parse::<Ratio>().unwrap().split(4095), (0, 2047, 2048));
        assert_eq!("1:1:2".parse::<Ratio>().unwrap(), r);
        assert!("000".parse::<Ratio>().is_err());
        assert!("12".parse::<Ratio>().is_err());
        assert!("1a2".parse::<Ratio>().is_err());
        let (on, off, ex) = "116".parse::<Ratio>().unwrap().split(2048);
        assert_eq!(on + off + ex, 2048);
        // The largest parts a flag can give, on a large buffer: exact, no overflow.
        let big: Ratio = "4294967295:4294967295:1".parse().unwrap();
        let (on, off, ex) = big.split(usize::MAX / 2);
        assert_eq!(on + off + ex, usize::MAX / 2);
        assert_eq!(on, off);
    }
}
