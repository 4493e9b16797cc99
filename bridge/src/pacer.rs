//! Pacers: one per speed mode, each deciding which samples to release and what time it is.
//!
//! - [`Pacer::Max`]: as fast as possible; time is sample time. Samples are released in batches
//!   that end at the first sample reaching the next message's due time, so messages interleave
//!   with samples exactly as they would live; the wall clock is not read.
//! - [`Pacer::Paced`]: files and the simulator at real time (or a factor): samples are released
//!   when the wall clock, mapped onto sample time from the first sample, reaches them; the
//!   schedule runs on the same mapping.
//! - [`Pacer::Live`]: sensor boards with their own clocks: everything that has arrived is taken
//!   in, waiting on the ports until the next message is due; the schedule runs on the host's
//!   monotonic clock from the start (samples or not), so messages keep their rate while a board
//!   is unplugged.
//!
//! Each [`Pacer::pass`] reads the clock once (not in `Max`). Several feeds (one per retina) are
//! merged by sample time in `Max` and `Paced`.

use std::time::{Duration, Instant};

use totflow_core::{Sample, TimeUs};

use crate::source::{Source, SourceEvent};

/// Samples released per pass at most, so commands and the schedule are served during a flood.
const BATCH: usize = 1000;
/// Longest sleep or port wait of one pass.
const MAX_WAIT: Duration = Duration::from_millis(5);

/// One retina's source with the sample it has read ahead.
pub struct Feed {
    /// The source.
    pub source: Box<dyn Source>,
    head: Option<Sample>,
    ended: bool,
}

impl Feed {
    /// A feed over `source`.
    pub fn new(source: Box<dyn Source>) -> Feed {
        Feed {
            source,
            head: None,
            ended: false,
        }
    }

    /// Whether the source has ended and everything it gave was released.
    pub fn done(&self) -> bool {
        self.ended && self.head.is_none()
    }
}

/// What a feed hands to the pump.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A sample to process.
    Sample(Sample),
    /// The feed's clock restarted.
    Restart,
    /// Input skipped: how many items and the reason (already counted by the source).
    Bad(u64, String),
    /// Body rates `(p, q)`, rad/s, at `t` on the feed's clock ([`SourceEvent::Rates`]).
    Rates(TimeUs, f64, f64),
}

/// The result of one pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pass {
    /// Schedule time after the pass (`None` before the first sample of a non-live run).
    pub now: Option<TimeUs>,
    /// Every feed has ended and everything was released.
    pub ended: bool,
}

/// Paced mapping of wall time onto sample time.
#[derive(Debug, Clone, Copy)]
pub struct Mapping {
    /// Sample time at `wall0`.
    pub t0: TimeUs,
    /// The wall instant of `t0`.
    pub wall0: Instant,
    /// Sample seconds per wall second.
    pub factor: f64,
}

impl Mapping {
    /// The wall instant of sample time `t`.
    pub fn wall(&self, t: TimeUs) -> Instant {
        let s = ((t - self.t0) as f64 * 1e-6 / self.factor).max(0.0);
        self.wall0 + Duration::from_secs_f64(s)
    }
    /// The sample time at wall instant `w`.
    pub fn sample_time(&self, w: Instant) -> TimeUs {
        let us = w.saturating_duration_since(self.wall0).as_secs_f64() * 1e6 * self.factor;
        self.t0 + us as i64
    }
}

/// The pacer of a run (see the module docs).
pub enum Pacer {
    /// As fast as possible.
    Max {
        /// The newest released sample time.
        now: Option<TimeUs>,
    },
    /// Real time or a factor, for files and the simulator.
    Paced {
        /// Speed factor.
        factor: f64,
        /// Set at the first sample.
        map: Option<Mapping>,
    },
    /// Live boards on the host clock.
    Live {
        /// Host time zero.
        start: Instant,
    },
}

/// Pulls the next event of a non-live feed into its head; non-sample events go to `sink`.
fn fill(i: usize, f: &mut Feed, sink: &mut impl FnMut(usize, Event)) -> Result<(), String> {
    while f.head.is_none() && !f.ended {
        match f.source.poll(Duration::ZERO) {
            SourceEvent::Sample(s) => f.head = Some(s),
            SourceEvent::Restart => sink(i, Event::Restart),
            SourceEvent::Bad(n, why) => sink(i, Event::Bad(n, why)),
            SourceEvent::Rates { t, p, q } => sink(i, Event::Rates(t, p, q)),
            SourceEvent::Idle => break,
            SourceEvent::End => f.ended = true,
            SourceEvent::Fatal(why) => return Err(why),
        }
    }
    Ok(())
}

/// The feed whose head is the earliest sample.
fn earliest(feeds: &[Feed]) -> Option<(usize, TimeUs)> {
    feeds
        .iter()
        .enumerate()
        .filter_map(|(i, f)| f.head.map(|s| (i, s.t)))
        .min_by_key(|&(i, t)| (t, i))
}

impl Pacer {
    /// The pacer for a run: live when any feed is live, else max or paced by `factor`
    /// (`None` = max).
    pub fn new(live: bool, factor: Option<f64>) -> Pacer {
        match (live, factor) {
            (true, _) => Pacer::Live {
                start: Instant::now(),
            },
            (false, None) => Pacer::Max { now: None },
            (false, Some(factor)) => Pacer::Paced { factor, map: None },
        }
    }

    /// Sample time ↔ wall time, where there is one (paced: from the first sample; live: the
    /// host clock).
    pub fn mapping(&self) -> Option<Mapping> {
        match self {
            Pacer::Max { .. } => None,
            Pacer::Paced { map, .. } => *map,
            Pacer::Live { start } => Some(Mapping {
                t0: TimeUs(0),
                wall0: *start,
                factor: 1.0,
            }),
        }
    }

    /// Takes in what is due from the feeds (samples, restarts and bad input go to `sink` with
    /// the feed index) and says what time it is. `next_due` is the next message's due time.
    pub fn pass(
        &mut self,
        feeds: &mut [Feed],
        next_due: Option<TimeUs>,
        sink: &mut impl FnMut(usize, Event),
    ) -> Result<Pass, String> {
        match self {
            Pacer::Max { now } => {
                for _ in 0..BATCH {
                    for (i, f) in feeds.iter_mut().enumerate() {
                        fill(i, f, sink)?;
                    }
                    let Some((i, t)) = earliest(feeds) else { break };
                    if let Some(s) = feeds[i].head.take() {
                        sink(i, Event::Sample(s));
                    }
                    *now = Some(now.map_or(t, |n| n.max(t)));
                    // The schedule follows the samples: stop when a message is due.
                    if next_due.is_none_or(|d| t >= d) {
                        break;
                    }
                }
                Ok(Pass {
                    now: *now,
                    ended: feeds.iter().all(Feed::done),
                })
            }
            Pacer::Paced { factor, map } => {
                for (i, f) in feeds.iter_mut().enumerate() {
                    fill(i, f, sink)?;
                }
                let wall = Instant::now();
                if map.is_none()
                    && let Some((_, t0)) = earliest(feeds)
                {
                    *map = Some(Mapping {
                        t0,
                        wall0: wall,
                        factor: *factor,
                    });
                }
                let Some(m) = *map else {
                    return Ok(Pass {
                        now: None,
                        ended: feeds.iter().all(Feed::done),
                    });
                };
                let now = m.sample_time(wall);
                for _ in 0..BATCH {
                    let Some((i, t)) = earliest(feeds) else { break };
                    if t > now {
                        break;
                    }
                    if let Some(s) = feeds[i].head.take() {
                        sink(i, Event::Sample(s));
                    }
                    fill(i, &mut feeds[i], sink)?;
                }
                Ok(Pass {
                    now: Some(now),
                    ended: feeds.iter().all(Feed::done),
                })
            }
            Pacer::Live { start } => {
                // Block on the ports until data comes or the next message is due (the port's
                // timeout is millisecond-grained: messages may leave up to ~1 ms late; the rate
                // does not drift, as due times are fixed), then take in everything there is.
                let host = |s: &Instant| TimeUs(s.elapsed().as_micros() as i64);
                let until = next_due.map_or(MAX_WAIT.as_micros() as i64, |d| d - host(start));
                let per_feed = Duration::from_micros(
                    (until.clamp(0, MAX_WAIT.as_micros() as i64) as u64)
                        / feeds.len().max(1) as u64,
                );
                for (i, f) in feeds.iter_mut().enumerate() {
                    let mut wait = per_feed;
                    for _ in 0..BATCH {
                        let ev = f.source.poll(wait);
                        wait = Duration::ZERO;
                        match ev {
                            SourceEvent::Sample(s) => sink(i, Event::Sample(s)),
                            SourceEvent::Restart => sink(i, Event::Restart),
                            SourceEvent::Bad(n, why) => sink(i, Event::Bad(n, why)),
                            SourceEvent::Rates { t, p, q } => sink(i, Event::Rates(t, p, q)),
                            SourceEvent::Idle => break,
                            SourceEvent::End => {
                                f.ended = true;
                                break;
                            }
                            SourceEvent::Fatal(why) => return Err(why),
                        }
                    }
                }
                Ok(Pass {
                    now: Some(host(start)),
                    ended: feeds.iter().all(Feed::done),
                })
            }
        }
    }

    /// Paced only: sleeps until the next sample or message is due (at most 5 ms).
    pub fn idle(&self, feeds: &[Feed], next_due: Option<TimeUs>) {
        let Pacer::Paced { map: Some(m), .. } = self else {
            return;
        };
        let next = [earliest(feeds).map(|e| e.1), next_due]
            .into_iter()
            .flatten()
            .min();
        if let Some(t) = next {
            let d = m.wall(t).saturating_duration_since(Instant::now());
            if !d.is_zero() {
                crate::machine::sleep(d.min(MAX_WAIT));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scripted non-live source.
    struct Script(std::collections::VecDeque<SourceEvent>);
    impl Source for Script {
        fn poll(&mut self, _wait: Duration) -> SourceEvent {
            self.0.pop_front().unwrap_or(SourceEvent::End)
        }
    }

    fn feed(times_us: &[i64]) -> Feed {
        Feed::new(Box::new(Script(
            times_us
                .iter()
                .map(|&t| {
                    SourceEvent::Sample(Sample {
                        t: TimeUs(t),
                        px: [0.5; 12],
                    })
                })
                .collect(),
        )))
    }

    #[test]
    fn max_batches_end_where_a_message_is_due_and_feeds_merge_by_time() {
        let mut feeds = vec![feed(&[0, 1000, 2000, 3000, 4000]), feed(&[500, 1500, 2500])];
        let mut p = Pacer::new(false, None);
        let mut got = Vec::new();
        let pass = p
            .pass(&mut feeds, Some(TimeUs(2000)), &mut |i, e| {
                if let Event::Sample(s) = e {
                    got.push((i, s.t.0));
                }
            })
            .unwrap();
        assert_eq!(got, [(0, 0), (1, 500), (0, 1000), (1, 1500), (0, 2000)]);
        assert_eq!(
            pass,
            Pass {
                now: Some(TimeUs(2000)),
                ended: false
            }
        );
        got.clear();
        let pass = p
            .pass(&mut feeds, None, &mut |i, e| {
                if let Event::Sample(s) = e {
                    got.push((i, s.t.0));
                }
            })
            .unwrap();
        // No schedule: one sample per pass.
        assert_eq!(got, [(1, 2500)]);
        assert!(!pass.ended);
        let pass = p
            .pass(&mut feeds, Some(TimeUs(1_000_000)), &mut |_, _| {})
            .unwrap();
        assert_eq!(
            pass,
            Pass {
                now: Some(TimeUs(4000)),
                ended: true
            }
        );
    }

    #[test]
    fn paced_releases_samples_when_the_wall_clock_reaches_them() {
        let mut feeds = vec![feed(&[1_000_000, 1_010_000, 1_050_000, 9_000_000])];
        let mut p = Pacer::new(false, Some(1.0));
        let mut got = Vec::new();
        let pass = p
            .pass(&mut feeds, None, &mut |_, e| {
                if let Event::Sample(s) = e {
                    got.push(s.t)
                }
            })
            .unwrap();
        // The mapping starts at the first sample: only it is due at once.
        assert_eq!(got, [TimeUs(1_000_000)]);
        assert_eq!(pass.now, Some(TimeUs(1_000_000)));
        std::thread::sleep(Duration::from_millis(20));
        let pass = p
            .pass(&mut feeds, None, &mut |_, e| {
                if let Event::Sample(s) = e {
                    got.push(s.t)
                }
            })
            .unwrap();
        // However late this thread woke up: what was released is due, what is due was released.
        let now = pass.now.unwrap();
        assert!(now.0 >= 1_020_000, "{now:?}");
        assert!(
            got.len() >= 2 && got.iter().all(|&t| t <= now),
            "{got:?} {now:?}"
        );
        assert!(got.len() == 4 || now.0 < 9_000_000);
        let m = p.mapping().unwrap();
        assert_eq!(m.t0, TimeUs(1_000_000));
        assert_eq!(m.wall(TimeUs(1_000_000)), m.wall0);
    }
}
