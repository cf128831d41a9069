//! Fair share per client, on every transport that knows its caller (HTTP, gRPC, OIP): a
//! request rate with a burst (`--client-rate`, `--client-burst`, governor's GCRA) and a
//! number of requests in flight (`--client-max-in-flight`), per client; a keys-file entry
//! may override each. A client is its key's or certificate's name, or else its address
//! (IPv6: its /64). The routes of the `predict` scope are limited; a stream holds one slot
//! for its whole life and counts each frame against the rate.

use std::collections::HashMap;
use std::net::IpAddr;
use std::num::NonZeroU32;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use governor::clock::{Clock, DefaultClock};
use governor::{DefaultDirectRateLimiter, DefaultKeyedRateLimiter, Quota, RateLimiter};

use crate::error::{Result, SeaError};
use crate::telemetry::Metrics;

/// Limits of one client; `None`: the server's default (and there, no limit).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Limits {
    /// Requests (and stream frames) per second.
    pub rate: Option<f64>,
    /// How many may come at once above the rate (default: one second's worth).
    pub burst: Option<u32>,
    /// Requests being answered at once.
    pub max_in_flight: Option<usize>,
}

impl Limits {
    /// `self`, with `defaults` where it says nothing.
    fn or(self, defaults: Limits) -> Limits {
        Limits {
            rate: self.rate.or(defaults.rate),
            burst: self.burst.or(defaults.burst),
            max_in_flight: self.max_in_flight.or(defaults.max_in_flight),
        }
    }

    /// The rate as a GCRA quota, when there is one.
    fn quota(&self) -> Option<Quota> {
        let rate = self.rate.filter(|r| *r > 0.0)?;
        let burst = self.burst.unwrap_or(rate.ceil().max(1.0) as u32).max(1);
        let period = Duration::try_from_secs_f64(1.0 / rate)
            .ok()?
            .max(Duration::from_nanos(1));
        Some(Quota::with_period(period)?.allow_burst(NonZeroU32::new(burst)?))
    }

    /// Checks that a file's limits make sense.
    pub fn validate(&self) -> std::result::Result<(), String> {
        match (self.rate, self.burst, self.max_in_flight) {
            (Some(r), _, _) if !(r.is_finite() && r >= MIN_RATE) => {
                Err(format!("rate {r}: at least {MIN_RATE} requests/s"))
            }
            (_, Some(0), _) => Err("burst 0: at least 1".into()),
            (_, _, Some(0)) => Err("max_in_flight 0: at least 1".into()),
            _ => Ok(()),
        }
    }
}

/// The lowest rate accepted (one request in about 17 minutes).
const MIN_RATE: f64 = 0.001;

/// Who a request counts against.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Client {
    /// A key's or certificate's name, with its entry's limits.
    Named(Arc<str>),
    /// An unnamed caller, by address.
    Address(IpAddr),
}

impl Client {
    /// An unnamed client at `ip`: an IPv6 one by its /64, the block one host usually holds.
    pub fn address(ip: IpAddr) -> Client {
        Client::Address(match ip {
            IpAddr::V6(v6) => {
                let s = v6.segments();
                IpAddr::V6(std::net::Ipv6Addr::new(s[0], s[1], s[2], s[3], 0, 0, 0, 0))
            }
            v4 => v4,
        })
    }

    /// The metric label: the name, or `unnamed` (a scan of addresses makes no labels).
    fn label(&self) -> &str {
        match self {
            Client::Named(n) => n,
            Client::Address(_) => "unnamed",
        }
    }

    fn describe(&self) -> String {
        match self {
            Client::Named(n) => format!("client {n:?}"),
            Client::Address(a) => format!("client {a}"),
        }
    }
}

/// The client of a gRPC stream, put on its request by the edge: each frame is admitted
/// against its rate, and the stream's slot (requests in flight) goes with the stream.
#[derive(Clone)]
pub struct StreamClient {
    pub client: Client,
    pub limits: Limits,
    pub slot: Arc<InFlight>,
}

/// A named client's rate limiter, rebuilt when its limits change (a keys-file reload).
struct Named {
    limits: Limits,
    rate: Option<DefaultDirectRateLimiter>,
}

/// The per-client state; see the module doc.
pub struct FairShare {
    defaults: Limits,
    named: Mutex<HashMap<Arc<str>, Arc<Named>>>,
    /// Unnamed clients share the default quota, keyed by address (pruned as they go idle).
    addresses: Option<DefaultKeyedRateLimiter<IpAddr>>,
    checks: AtomicU64,
    in_flight: Arc<InFlightCounts>,
    metrics: Arc<Metrics>,
}

/// Requests in flight per client (a client leaves the map at 0).
type InFlightCounts = Mutex<HashMap<Client, usize>>;

/// Addresses kept before idle ones are pruned.
const PRUNE_ABOVE: usize = 4096;

/// One request in flight for its client, until dropped.
pub struct InFlight {
    slot: Option<(Arc<InFlightCounts>, Client)>,
    /// `sea_client_in_flight` of a named client.
    gauge: Option<prometheus::IntGauge>,
}

impl Drop for InFlight {
    fn drop(&mut self) {
        if let Some(g) = &self.gauge {
            g.dec();
        }
        if let Some((map, client)) = self.slot.take() {
            let mut m = map.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(n) = m.get_mut(&client) {
                *n -= 1;
                if *n == 0 {
                    m.remove(&client);
                }
            }
        }
    }
}

impl FairShare {
    /// With the server's default limits (from the flags).
    pub fn new(defaults: Limits, metrics: Arc<Metrics>) -> FairShare {
        FairShare {
            defaults,
            named: Mutex::default(),
            addresses: defaults.quota().map(RateLimiter::keyed),
            checks: AtomicU64::new(0),
            in_flight: Arc::default(),
            metrics,
        }
    }

    /// Admits one request of `client` (`limits`: its entry's) against its rate and its
    /// requests in flight; the slot is held until the returned guard drops.
    pub fn admit(&self, client: &Client, limits: Limits) -> Result<InFlight> {
        // The slot first: a refusal for requests in flight costs no rate.
        let slot = self.hold(client, limits)?;
        self.take_rate(client, limits.or(self.defaults))?;
        Ok(slot)
    }

    /// A slot of `client`'s requests in flight (no rate: a stream's frames pay that).
    pub fn hold(&self, client: &Client, limits: Limits) -> Result<InFlight> {
        let limits = limits.or(self.defaults);
        let Some(max) = limits.max_in_flight else {
            return Ok(InFlight {
                slot: None,
                gauge: None,
            });
        };
        let mut m = self.in_flight.lock().unwrap_or_else(|p| p.into_inner());
        let n = m.entry(client.clone()).or_insert(0);
        if *n >= max {
            drop(m);
            return Err(self.refuse(
                client,
                "in_flight",
                format!(
                    "{} has {max} requests in flight, the most it may; retry when one is answered",
                    client.describe()
                ),
                1,
            ));
        }
        *n += 1;
        let gauge = match client {
            Client::Named(name) => {
                let g = self.metrics.client_in_flight.with_label_values(&[&**name]);
                g.inc();
                Some(g)
            }
            Client::Address(_) => None,
        };
        Ok(InFlight {
            slot: Some((self.in_flight.clone(), client.clone())),
            gauge,
        })
    }

    /// Admits one stream frame against its client's rate.
    pub fn admit_frame(&self, client: &Client, limits: Limits) -> Result<()> {
        self.take_rate(client, limits.or(self.defaults))
    }

    fn take_rate(&self, client: &Client, limits: Limits) -> Result<()> {
        let refused = match client {
            Client::Named(name) => {
                let named = self.named(name, limits);
                match &named.rate {
                    Some(r) => r.check().err(),
                    None => None,
                }
            }
            Client::Address(addr) => {
                let Some(keyed) = &self.addresses else {
                    return Ok(());
                };
                if self
                    .checks
                    .fetch_add(1, Ordering::Relaxed)
                    .is_multiple_of(1024)
                    && keyed.len() > PRUNE_ABOVE
                {
                    keyed.retain_recent();
                }
                keyed.check_key(addr).err()
            }
        };
        let Some(not_until) = refused else {
            return Ok(());
        };
        let wait = not_until.wait_time_from(DefaultClock::default().now());
        let retry_after_s = wait.as_secs_f64().ceil().max(1.0) as u32;
        Err(self.refuse(
            client,
            "rate",
            format!(
                "{} is over its rate ({} requests/s, burst {}); retry after {retry_after_s}s",
                client.describe(),
                limits.rate.unwrap_or_default(),
                limits
                    .burst
                    .unwrap_or(limits.rate.unwrap_or(1.0).ceil() as u32)
            ),
            retry_after_s,
        ))
    }

    /// The named client's limiter, made (or remade, if its limits changed) on use.
    fn named(&self, name: &Arc<str>, limits: Limits) -> Arc<Named> {
        let mut m = self.named.lock().unwrap_or_else(|p| p.into_inner());
        match m.get(name) {
            Some(n) if n.limits == limits => n.clone(),
            _ => {
                let n = Arc::new(Named {
                    limits,
                    rate: limits.quota().map(RateLimiter::direct),
                });
                m.insert(name.clone(), n.clone());
                n
            }
        }
    }

    fn refuse(&self, client: &Client, reason: &str, message: String, retry: u32) -> SeaError {
        self.metrics
            .client_rejections
            .with_label_values(&[client.label(), reason])
            .inc();
        SeaError::RateLimited {
            message,
            retry_after_s: retry,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fair(defaults: Limits) -> FairShare {
        FairShare::new(defaults, Arc::new(Metrics::new()))
    }

    #[test]
    fn a_burst_is_admitted_then_the_rate_holds_each_client_to_its_own() {
        let f = fair(Limits {
            rate: Some(0.5),
            burst: Some(2),
            max_in_flight: None,
        });
        let a = Client::Named("a".into());
        let b = Client::Address("127.0.0.1".parse().unwrap());
        for _ in 0..2 {
            f.admit(&a, Limits::default()).unwrap();
            f.admit_frame(&b, Limits::default()).unwrap();
        }
        let e = f.admit(&a, Limits::default()).err().unwrap();
        assert_eq!(e.code(), "rate_limited");
        assert_eq!(e.retry_after_s(), Some(2), "{e}");
        assert!(e.to_string().contains("\"a\""), "{e}");
        assert!(f.admit_frame(&b, Limits::default()).is_err());
        // Its entry's limits win over the defaults.
        let wide = Limits {
            rate: Some(1000.0),
            burst: Some(100),
            max_in_flight: None,
        };
        for _ in 0..50 {
            f.admit(&a, wide).unwrap();
        }
        let text = f.metrics.render();
        assert!(text.contains(r#"sea_client_rejections_total{client="a",reason="rate"} 1"#));
        assert!(text.contains(r#"sea_client_rejections_total{client="unnamed",reason="rate"} 1"#));
    }

    #[test]
    fn requests_in_flight_are_held_until_their_guard_drops() {
        let f = fair(Limits {
            max_in_flight: Some(2),
            ..Limits::default()
        });
        let a = Client::Named("a".into());
        let (one, _two) = (
            f.admit(&a, Limits::default()),
            f.admit(&a, Limits::default()),
        );
        let e = f.admit(&a, Limits::default()).err().unwrap();
        assert!(e.to_string().contains("2 requests in flight"), "{e}");
        assert!(
            f.admit(&Client::Named("b".into()), Limits::default())
                .is_ok()
        );
        drop(one);
        assert!(f.admit(&a, Limits::default()).is_ok());
        // Nothing in flight, nothing kept.
        drop(_two);
        assert!(f.in_flight.lock().unwrap().is_empty());
    }

    #[test]
    fn a_refusal_for_requests_in_flight_costs_no_rate() {
        let f = fair(Limits {
            rate: Some(0.01),
            burst: Some(2),
            max_in_flight: Some(1),
        });
        let a = Client::Named("a".into());
        let first = f.admit(&a, Limits::default()).unwrap();
        let e = f.admit(&a, Limits::default()).err().unwrap();
        assert!(e.to_string().contains("in flight"), "{e}");
        drop(first);
        // The burst's second token is still there.
        assert!(f.admit(&a, Limits::default()).is_ok());
        let e = f.admit(&a, Limits::default()).err().unwrap();
        assert!(e.to_string().contains("over its rate"), "{e}");
    }

    #[test]
    fn ipv6_clients_are_their_64_and_ipv4_ones_their_address() {
        let v6 = |s: &str| Client::address(s.parse().unwrap());
        assert_eq!(v6("2001:db8:1:2::1"), v6("2001:db8:1:2:ffff::9"));
        assert_ne!(v6("2001:db8:1:2::1"), v6("2001:db8:1:3::1"));
        assert_ne!(v6("10.0.0.1"), v6("10.0.0.2"));
    }

    #[test]
    fn without_limits_everything_is_admitted() {
        let f = fair(Limits::default());
        let a = Client::Address("10.0.0.1".parse().unwrap());
        for _ in 0..1000 {
            f.admit(&a, Limits::default()).unwrap();
        }
        assert!(
            Limits {
                rate: Some(0.0),
                ..Limits::default()
            }
            .validate()
            .is_err()
        );
        assert!(
            Limits {
                burst: Some(0),
                ..Limits::default()
            }
            .validate()
            .is_err()
        );
    }
}
