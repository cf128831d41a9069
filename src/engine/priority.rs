//! Priority levels (Triton's): level 1 is the highest. A request asks for a level (HTTP's
//! `priority` option, gRPC's `priority` field, OIP's `priority` parameter); its key may cap
//! it (a keys-file entry's `priority`: the highest level the key may use). Each level has
//! its queue policy — how many of its images may wait, its default deadline, and whether a
//! full queue refuses at once or waits up to the deadline, and the largest batch its images
//! join. A share of the queue slots and of the memory budget is held for level 1, the
//! batcher fills each batch from the highest non-empty level first, and lower levels' CPU
//! work runs at a lower OS priority while level 1 is active ([`super::cpu`]).

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::error::{Result, SeaError};

/// The most levels a server may have (bounds the metric labels).
pub const MAX_LEVELS: u8 = 8;

/// A resolved level, `1..=levels` (1 is the highest).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Priority(u8);

impl Priority {
    /// The highest level.
    pub const TOP: Priority = Priority(1);

    /// The level's number (1 is the highest).
    pub fn level(self) -> u8 {
        self.0
    }

    /// The level `n` below this one (tests and `sea-serve eval`).
    pub fn lower_by(self, n: u8) -> Priority {
        Priority((self.0 + n).min(MAX_LEVELS))
    }

    /// The level's index in per-level tables (0 for level 1).
    pub fn index(self) -> usize {
        usize::from(self.0 - 1)
    }

    /// The metric label: the level's number.
    pub fn label(self) -> &'static str {
        ["1", "2", "3", "4", "5", "6", "7", "8"][self.index()]
    }
}

/// What a request says about its level: what it asks (none: the default) and the highest
/// level its caller may use (none: any).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Ask {
    pub level: Option<u8>,
    pub ceiling: Option<u8>,
}

impl Ask {
    /// Asks for `level` (0 or none: the default, as OIP and proto3 say "unset").
    pub fn level(level: Option<u64>) -> Result<Ask> {
        match level {
            None | Some(0) => Ok(Ask::default()),
            Some(l) => u8::try_from(l)
                .map(|l| Ask {
                    level: Some(l),
                    ceiling: None,
                })
                .map_err(|_| SeaError::BadOptions(format!("priority {l} is not a level"))),
        }
    }

    /// The same ask, capped at `ceiling` (a key's highest level).
    pub fn capped(self, ceiling: Option<u8>) -> Ask {
        Ask { ceiling, ..self }
    }
}

/// What a full level does with one more request.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum WhenFull {
    /// Refuse at once (503 `overloaded` with `Retry-After`).
    #[default]
    Reject,
    /// Wait for a place up to the request's deadline (or, with none, a bounded wait).
    Wait,
}

/// One level's queue policy (Triton's `ModelQueuePolicy`); `None`: the model's own.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QueuePolicy {
    /// Images of this level that may wait (within the model's `max_queue_size`).
    pub max_queue_size: Option<usize>,
    /// Deadline of this level's requests that bring none, ms (0: none).
    pub default_deadline_ms: Option<u64>,
    /// What a full level does (default: reject).
    pub when_full: Option<WhenFull>,
    /// Largest batch an image of this level joins (within the model's `max_batch_size`; not
    /// Triton's): a small one for bulk levels bounds how long a batch that is computing
    /// makes a higher level's image wait.
    pub max_batch_size: Option<usize>,
}

impl QueuePolicy {
    /// `--queue-policy LEVEL:key=value,...` (keys: `max_queue_size`, `default_deadline_ms`,
    /// `when_full=reject|wait`, `max_batch_size`).
    pub fn parse_flag(s: &str) -> std::result::Result<(u8, QueuePolicy), String> {
        let (level, rest) = s
            .split_once(':')
            .ok_or_else(|| format!("{s:?}: expected LEVEL:key=value,..."))?;
        let level: u8 = level
            .trim()
            .parse()
            .map_err(|_| format!("{s:?}: {level:?} is not a level"))?;
        let mut p = QueuePolicy::default();
        for kv in rest.split(',').filter(|kv| !kv.trim().is_empty()) {
            let (k, v) = kv
                .split_once('=')
                .ok_or_else(|| format!("{s:?}: {kv:?} is not key=value"))?;
            let number = || {
                v.trim()
                    .parse::<u64>()
                    .map_err(|_| format!("{s:?}: {k}={v} is not a number"))
            };
            match k.trim() {
                "max_queue_size" => p.max_queue_size = Some(number()? as usize),
                "default_deadline_ms" => p.default_deadline_ms = Some(number()?),
                "max_batch_size" => p.max_batch_size = Some(number()? as usize),
                "when_full" => {
                    p.when_full = Some(
                        <WhenFull as clap::ValueEnum>::from_str(v.trim(), false)
                            .map_err(|_| format!("{s:?}: when_full is reject or wait"))?,
                    )
                }
                other => {
                    return Err(format!(
                        "{s:?}: unknown key {other:?} (max_queue_size, default_deadline_ms, when_full, max_batch_size)"
                    ));
                }
            }
        }
        Ok((level, p))
    }

    /// `self`, with `base` where it says nothing.
    fn or(self, base: QueuePolicy) -> QueuePolicy {
        QueuePolicy {
            max_queue_size: self.max_queue_size.or(base.max_queue_size),
            default_deadline_ms: self.default_deadline_ms.or(base.default_deadline_ms),
            when_full: self.when_full.or(base.when_full),
            max_batch_size: self.max_batch_size.or(base.max_batch_size),
        }
    }
}

/// The levels of a server and each one's policy (`--priority-levels`, `--default-priority`,
/// `--priority-reserved-percent`, `--queue-policy`; a model's `config.json` may override the
/// policies).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Levels {
    count: u8,
    default: u8,
    /// Percent of the queue slots and memory budget held for level 1.
    reserved_percent: u8,
    policies: [QueuePolicy; MAX_LEVELS as usize],
}

impl Default for Levels {
    /// One level: no priorities.
    fn default() -> Self {
        Levels {
            count: 1,
            default: 1,
            reserved_percent: 0,
            policies: [QueuePolicy::default(); MAX_LEVELS as usize],
        }
    }
}

impl Levels {
    /// Checks the flags' values.
    pub fn new(
        count: u8,
        default: u8,
        reserved_percent: u8,
        policies: &[(u8, QueuePolicy)],
    ) -> std::result::Result<Levels, String> {
        if !(1..=MAX_LEVELS).contains(&count) {
            return Err(format!("--priority-levels {count}: 1 to {MAX_LEVELS}"));
        }
        if !(1..=count).contains(&default) {
            return Err(format!(
                "--default-priority {default}: a level in 1..={count}"
            ));
        }
        if reserved_percent > 90 {
            return Err(format!(
                "--priority-reserved-percent {reserved_percent}: at most 90"
            ));
        }
        let mut levels = Levels {
            count,
            default,
            reserved_percent: if count == 1 { 0 } else { reserved_percent },
            ..Levels::default()
        };
        levels.override_policies(policies)?;
        Ok(levels)
    }

    /// These levels with `policies` over their own (a model's `config.json`).
    pub fn override_policies(
        &mut self,
        policies: &[(u8, QueuePolicy)],
    ) -> std::result::Result<(), String> {
        for (level, p) in policies {
            if !(1..=self.count).contains(level) {
                return Err(format!(
                    "queue policy of level {level}: the levels are 1..={}",
                    self.count
                ));
            }
            for (key, value) in [
                ("max_queue_size", p.max_queue_size),
                ("max_batch_size", p.max_batch_size),
            ] {
                if value == Some(0) {
                    return Err(format!("queue policy of level {level}: {key} 0"));
                }
            }
            let i = usize::from(level - 1);
            self.policies[i] = p.or(self.policies[i]);
        }
        Ok(())
    }

    /// How many levels there are.
    pub fn count(&self) -> u8 {
        self.count
    }

    /// The level of requests that ask none.
    pub fn default_level(&self) -> u8 {
        self.default
    }

    /// Every level, highest first.
    pub fn all(&self) -> impl Iterator<Item = Priority> + use<> {
        (1..=self.count).map(Priority)
    }

    /// The lowest level (bulk work: `sea-serve eval`).
    pub fn lowest(&self) -> Priority {
        Priority(self.count)
    }

    /// The level a request gets: what it asks, or the default, lowered to its caller's
    /// ceiling; a level that does not exist is refused (422).
    pub fn resolve(&self, ask: Ask) -> Result<Priority> {
        let asked = ask.level.unwrap_or(self.default);
        if !(1..=self.count).contains(&asked) {
            return Err(SeaError::BadOptions(format!(
                "priority {asked}: this server's levels are 1 (highest) to {}",
                self.count
            )));
        }
        let ceiling = ask.ceiling.unwrap_or(1).clamp(1, self.count);
        Ok(Priority(asked.max(ceiling)))
    }

    /// The level's policy.
    pub fn policy(&self, p: Priority) -> QueuePolicy {
        self.policies[p.index()]
    }

    /// The largest batch an image of level `p` joins, of batches of at most `model_max`.
    pub fn max_batch(&self, p: Priority, model_max: usize) -> usize {
        let model_max = model_max.max(1);
        self.policy(p)
            .max_batch_size
            .map_or(model_max, |n| n.clamp(1, model_max))
    }

    /// The level's default deadline, if its policy sets one (0: none, over the server's).
    pub fn default_deadline(&self, p: Priority) -> Option<Option<Duration>> {
        self.policy(p)
            .default_deadline_ms
            .map(|ms| (ms > 0).then(|| Duration::from_millis(ms)))
    }

    /// Of `total` units, those held for level 1 (none with one level).
    pub fn reserved_of(&self, total: u64) -> u64 {
        if self.count == 1 {
            return 0;
        }
        (total * u64::from(self.reserved_percent))
            .div_ceil(100)
            .min(total.saturating_sub(1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_request_gets_its_level_or_the_default_lowered_to_its_ceiling() {
        let l = Levels::new(3, 2, 25, &[]).unwrap();
        let ask = |level, ceiling| l.resolve(Ask { level, ceiling }).map(Priority::level);
        assert_eq!(ask(None, None).unwrap(), 2);
        assert_eq!(ask(Some(1), None).unwrap(), 1);
        assert_eq!(ask(Some(1), Some(3)).unwrap(), 3);
        assert_eq!(ask(None, Some(3)).unwrap(), 3);
        assert_eq!(ask(Some(3), Some(1)).unwrap(), 3);
        assert!(matches!(ask(Some(4), None), Err(SeaError::BadOptions(_))));
        assert!(matches!(
            Ask::level(Some(300)),
            Err(SeaError::BadOptions(_))
        ));
        assert_eq!(Ask::level(Some(0)).unwrap(), Ask::default());
    }

    #[test]
    fn policies_parse_from_flags_and_override_field_by_field() {
        let (level, p) = QueuePolicy::parse_flag("2:max_queue_size=8,when_full=wait").unwrap();
        assert_eq!(level, 2);
        assert_eq!(p.max_queue_size, Some(8));
        assert_eq!(p.when_full, Some(WhenFull::Wait));
        let mut l = Levels::new(2, 1, 25, &[(2, p)]).unwrap();
        let (_, deadline) = QueuePolicy::parse_flag("2:default_deadline_ms=500").unwrap();
        l.override_policies(&[(2, deadline)]).unwrap();
        let two = l.policy(Priority(2));
        assert_eq!(two.max_queue_size, Some(8));
        assert_eq!(two.when_full, Some(WhenFull::Wait));
        assert_eq!(
            l.default_deadline(Priority(2)),
            Some(Some(Duration::from_millis(500)))
        );
        assert_eq!(l.default_deadline(Priority(1)), None);
        let (_, small) = QueuePolicy::parse_flag("2:max_batch_size=2").unwrap();
        l.override_policies(&[(2, small)]).unwrap();
        assert_eq!(l.max_batch(Priority(2), 8), 2);
        assert_eq!(l.max_batch(Priority(2), 1), 1);
        assert_eq!(l.max_batch(Priority(1), 8), 8);
        assert_eq!(l.policy(Priority(2)).max_queue_size, Some(8));
        for bad in [
            "2",
            "x:max_queue_size=1",
            "2:size=1",
            "2:when_full=later",
            "2:max_queue_size=-1",
            "2:max_batch_size=x",
        ] {
            assert!(QueuePolicy::parse_flag(bad).is_err(), "{bad}");
        }
        let (_, zero) = QueuePolicy::parse_flag("2:max_batch_size=0").unwrap();
        assert!(Levels::new(2, 1, 25, &[(2, zero)]).is_err());
        assert!(Levels::new(2, 1, 25, &[(3, QueuePolicy::default())]).is_err());
        assert!(Levels::new(9, 1, 25, &[]).is_err());
        assert!(Levels::new(2, 3, 25, &[]).is_err());
    }

    #[test]
    fn level_one_holds_a_share_and_never_everything() {
        let l = Levels::new(2, 1, 25, &[]).unwrap();
        assert_eq!(l.reserved_of(64), 16);
        assert_eq!(l.reserved_of(1), 0);
        assert_eq!(l.reserved_of(3), 1);
        assert_eq!(Levels::default().reserved_of(64), 0);
    }
}
