//! A small command-line argument reader: positional arguments, `--flag value`, `--flag=value`
//! and boolean `--switch`es. Each subcommand declares which switches take no value.

use crate::{Error, Result};
use std::collections::BTreeMap;
use std::str::FromStr;

#[derive(Debug, Default, Clone)]
pub struct Args {
    pub positional: Vec<String>,
    opts: BTreeMap<String, Vec<String>>,
    switches: Vec<String>,
    used: std::cell::RefCell<Vec<String>>,
}

impl Args {
    /// Parse `args`; names in `switches` (without `--`) take no value.
    pub fn parse(args: &[String], switches: &[&str]) -> Result<Args> {
        let mut out = Args::default();
        let mut i = 0;
        while i < args.len() {
            let a = &args[i];
            if let Some(name) = a.strip_prefix("--") {
                if let Some((k, v)) = name.split_once('=') {
                    out.opts
                        .entry(k.to_string())
                        .or_default()
                        .push(v.to_string());
                } else if switches.contains(&name) {
                    out.switches.push(name.to_string());
                } else {
                    let v = args
                        .get(i + 1)
                        .ok_or_else(|| Error::usage(format!("--{name} needs a value")))?;
                    out.opts
                        .entry(name.to_string())
                        .or_default()
                        .push(v.clone());
                    i += 1;
                }
            } else {
                out.positional.push(a.clone());
            }
            i += 1;
        }
        Ok(out)
    }

    pub fn flag(&self, name: &str) -> bool {
        self.used.borrow_mut().push(name.to_string());
        self.switches.iter().any(|s| s == name)
    }

    pub fn get(&self, name: &str) -> Option<&str> {
        self.used.borrow_mut().push(name.to_string());
        self.opts
            .get(name)
            .and_then(|v| v.last())
            .map(|s| s.as_str())
    }

    pub fn require(&self, name: &str) -> Result<&str> {
        self.get(name)
            .ok_or_else(|| Error::usage(format!("missing required option --{name}")))
    }

    /// Parse an option's value; a bad value is an error naming the option.
    pub fn parse_opt<T: FromStr>(&self, name: &str) -> Result<Option<T>> {
        match self.get(name) {
            None => Ok(None),
            Some(s) => s.parse::<T>().map(Some).map_err(|_| {
                Error::usage(format!(
                    "--{name}: cannot parse {s:?} as {}",
                    std::any::type_name::<T>()
                ))
            }),
        }
    }

    pub fn parse_or<T: FromStr>(&self, name: &str, default: T) -> Result<T> {
        Ok(self.parse_opt(name)?.unwrap_or(default))
    }

    /// Error on any option or switch the command never asked about (typos).
    pub fn finish(&self) -> Result<()> {
        let used = self.used.borrow();
        for k in self.opts.keys().chain(self.switches.iter()) {
            if !used.iter().any(|u| u == k) {
                return Err(Error::usage(format!("unknown option --{k}")));
            }
        }
        Ok(())
    }
}
