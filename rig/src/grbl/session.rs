//! Talking to GRBL over the link: writing, one line in flight with its answer, soft resets, the
//! banner and settings at connect, status reports, and reopening the port after a cable pull
//! (with the decision whether GRBL kept its position).

use super::link::{LinkState, Pending, Reply, open_link, resolve_port};
use super::{
    GrblError, GrblFirmware, GrblSettings, Inner, MAX_RECONNECT_BACKOFF, MachineState, Outcome,
    SOFT_RESET, STATUS_ATTEMPTS, StatusReport,
};
use crate::sync::lock_unpoisoned as lock;
use std::io::Write;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tokio::sync::oneshot;
use tokio::time::Instant;

impl Inner {
    pub(super) fn write(&self, bytes: &[u8]) -> Result<(), GrblError> {
        let mut link = lock(&self.link);
        if !link.alive.load(Ordering::SeqCst) {
            return Err(self.disconnected());
        }
        link.writer
            .write_all(bytes)
            .and_then(|()| link.writer.flush())
            .map_err(|source| GrblError::Write {
                port: self.port.clone(),
                source,
            })
    }

    /// Reopens the port if it failed.
    pub(super) async fn ensure_link(&self) -> Result<(), GrblError> {
        if self.link_down() {
            let _line = self.commands.lock().await;
            if self.link_down() {
                self.reconnect().await?;
            }
        }
        Ok(())
    }

    pub(super) fn link_down(&self) -> bool {
        !lock(&self.link).alive.load(Ordering::SeqCst) || self.link_state().disconnected
    }

    /// Reopens a vanished or failed port: bounded attempts with doubling pauses. Caller holds
    /// `commands`.
    pub(super) async fn reconnect(&self) -> Result<(), GrblError> {
        let started = Instant::now();
        let attempts = self.options.reconnect_attempts.max(1);
        let mut pause = self.options.reconnect_backoff;
        let mut last = String::new();
        tracing::warn!(port = %self.port, "GRBL port failed; reopening it");
        for attempt in 1..=attempts {
            // USB re-enumeration takes a moment; so does a board that resets on open.
            tokio::time::sleep(pause).await;
            pause = (pause * 2).min(MAX_RECONNECT_BACKOFF);
            match self.reopen().await {
                Ok(()) => {
                    self.reconnects.fetch_add(1, Ordering::Relaxed);
                    tracing::info!(port = %self.port, attempt, "GRBL port reopened");
                    return Ok(());
                }
                Err(e) => {
                    tracing::debug!(port = %self.port, attempt, error = %e, "GRBL not back yet");
                    lock(&self.link).alive.store(false, Ordering::SeqCst);
                    last = e.to_string();
                }
            }
        }
        Err(GrblError::ReconnectFailed {
            port: self.selector.to_string(),
            attempts,
            waited: started.elapsed(),
            last,
        })
    }

    /// One reopening: the port, a status report, the end of a move that ran on, whether GRBL
    /// kept its position, a flushing reset, the `G92` zero back.
    pub(super) async fn reopen(&self) -> Result<(), GrblError> {
        let resets_before = self.link_state().resets;
        let port = resolve_port(&self.selector)?;
        let link = open_link(&port, self.options.baud_rate, &self.shared)?;
        let old = std::mem::replace(&mut *lock(&self.link), link);
        old.alive.store(false, Ordering::SeqCst);
        drop(old);
        let (mut report, _) = self.status().await?;
        // A move (or FluidNC's boot) goes on without the host: wait for it to end.
        let allowed = self.allowance(720.0, self.settings().max_rate);
        let started = Instant::now();
        while matches!(
            &report.state,
            MachineState::Run
                | MachineState::Jog
                | MachineState::Home
                | MachineState::Hold(1)
                | MachineState::Other(_)
        ) {
            if started.elapsed() > allowed {
                return Err(GrblError::NoAnswer {
                    port: self.port.clone(),
                    line: format!("? (until {:?} ends after the reconnect)", report.state),
                    waited: allowed,
                });
            }
            tokio::time::sleep(self.options.status_poll_interval).await;
            report = self.status().await?.0;
        }
        let state = self.link_state();
        let referenced = self.homed.load(Ordering::SeqCst);
        let expected = *lock(&self.expected_mpos);
        let mpos = self.machine_position(&state);
        let lost = if state.resets > resets_before {
            Some("GRBL restarted: it printed its banner when the port was reopened".to_string())
        } else if report.state == MachineState::Alarm {
            Some("GRBL is in the alarm state after the port was reopened (it restarted, or raised an alarm while the cable was out)".to_string())
        } else {
            match (expected, mpos) {
                (Some(expected), Some(mpos)) if (mpos - expected).abs() > self.tolerance() => {
                    Some(format!(
                        "GRBL's machine position is {mpos}° after the port was reopened, not the {expected}° it was commanded to (it restarted: power lost with the cable?)"
                    ))
                }
                _ => None,
            }
        };
        let wco = state.wco[self.options.axis.index()];
        // Whatever part of a line was in flight when the cable went must not run.
        self.soft_reset().await?;
        match lost {
            Some(why) if referenced => self.lose_reference(why),
            Some(_) => {}
            None if referenced && self.zero_by_g92.load(Ordering::SeqCst) => {
                if let Some(mpos) = mpos {
                    let work = mpos - wco;
                    self.line(&format!("G92 {}{work:.4}", self.options.axis.letter()))
                        .await?;
                }
            }
            None => {}
        }
        self.requested_resets
            .store(self.link_state().resets, Ordering::SeqCst);
        self.status().await?;
        Ok(())
    }

    pub(super) fn disconnected(&self) -> GrblError {
        GrblError::Disconnected {
            port: self.port.clone(),
        }
    }

    pub(super) async fn greet(&self) -> Result<(), GrblError> {
        self.soft_reset().await?;
        let banner = self.link_state().banner.unwrap_or_default();
        let Some(mut firmware) = GrblFirmware::from_banner(&banner) else {
            return Err(GrblError::UnsupportedVersion {
                port: self.port.clone(),
                banner,
            });
        };
        // Build info: FluidNC names itself here even with a customised start message.
        match self.line("$I").await {
            Ok(lines) => {
                let version = lines.iter().find_map(|l| l.strip_prefix("[VER:"));
                if let Some(rest) = version.and_then(|v| v.split_once(" FluidNC ")) {
                    let version = rest.1.split_whitespace().next().unwrap_or("").to_string();
                    firmware = GrblFirmware::FluidNc { version };
                }
            }
            Err(GrblError::Command { .. }) => tracing::debug!("GRBL has no build info ($I)"),
            Err(e) => return Err(e),
        }
        let _ = self.firmware.set(firmware);
        let lines = self.line("$$").await?;
        let settings = GrblSettings::parse(&lines, self.options.axis).map_err(|message| {
            GrblError::Settings {
                port: self.port.clone(),
                message,
            }
        })?;
        let _ = self.settings.set(settings);
        // Work offsets, to turn MPos into work positions before GRBL sends a WCO field.
        match self.line("$#").await {
            Ok(lines) => {
                let offset = |name: &str| {
                    lines
                        .iter()
                        .find_map(|l| l.strip_prefix(&format!("[{name}:"))?.strip_suffix(']'))
                        .map(|values| {
                            let mut out = [0.0; 4];
                            for (slot, v) in out.iter_mut().zip(values.split(',')) {
                                *slot = v.parse().unwrap_or(0.0);
                            }
                            out
                        })
                        .unwrap_or_default()
                };
                let (g54, g92) = (offset("G54"), offset("G92"));
                self.shared.state.send_modify(|s| {
                    s.g54 = g54;
                    for i in 0..4 {
                        s.wco[i] = g54[i] + g92[i];
                    }
                });
            }
            Err(GrblError::Command { .. }) => tracing::debug!("GRBL does not list offsets ($#)"),
            Err(e) => return Err(e),
        }
        self.status().await?;
        // The banner of a board that reset on open was no surprise.
        self.requested_resets
            .store(self.link_state().resets, Ordering::SeqCst);
        Ok(())
    }

    /// Writes 0x18 and waits for the banner; resends once.
    pub(super) async fn soft_reset(&self) -> Result<(), GrblError> {
        let mut rx = self.shared.state.subscribe();
        let before = rx.borrow_and_update().resets;
        for _ in 0..2 {
            self.requested_resets.fetch_add(1, Ordering::SeqCst);
            self.write(&[SOFT_RESET])?;
            let banner = tokio::time::timeout(
                self.options.reset_timeout,
                rx.wait_for(|s| s.resets > before || s.disconnected),
            )
            .await
            .map(|seen| seen.map(|s| s.disconnected));
            match banner {
                Ok(Ok(false)) => return Ok(()),
                Ok(_) => return Err(self.disconnected()),
                Err(_) => continue,
            }
        }
        Err(GrblError::NoBanner {
            port: self.port.clone(),
            waited: self.options.reset_timeout * 2,
        })
    }

    /// A fresh status report and the axis' work position in it.
    pub(super) async fn status(&self) -> Result<(StatusReport, f64), GrblError> {
        let mut rx = self.shared.state.subscribe();
        for _ in 0..STATUS_ATTEMPTS {
            let before = rx.borrow_and_update().statuses;
            self.write(b"?")?;
            let seen = tokio::time::timeout(
                self.options.reply_timeout,
                rx.wait_for(|s| s.statuses > before || s.disconnected),
            )
            .await
            .map(|seen| seen.map(|s| s.clone()));
            match seen {
                Ok(Ok(state)) if !state.disconnected => return self.position_in(state),
                Ok(_) => return Err(self.disconnected()),
                Err(_) => continue,
            }
        }
        Err(GrblError::NoAnswer {
            port: self.port.clone(),
            line: "?".into(),
            waited: self.options.reply_timeout * STATUS_ATTEMPTS,
        })
    }

    pub(super) fn position_in(&self, state: LinkState) -> Result<(StatusReport, f64), GrblError> {
        let report = state.status.ok_or_else(|| GrblError::Unexpected {
            port: self.port.clone(),
            what: "no status report yet".into(),
        })?;
        let i = self.options.axis.index();
        let position = match (&report.wpos, &report.mpos) {
            (Some(wpos), _) => wpos.get(i).copied(),
            (None, Some(mpos)) => mpos.get(i).map(|m| m - state.wco[i]),
            (None, None) => None,
        };
        match position {
            Some(position) => Ok((report, position)),
            None => Err(GrblError::Unexpected {
                port: self.port.clone(),
                what: format!(
                    "a status report without a position for axis {}: {report:?}",
                    self.options.axis.letter()
                ),
            }),
        }
    }

    /// One line that does not move, answered within `reply_timeout`. Caller holds `commands`.
    pub(super) async fn line(&self, line: &str) -> Result<Vec<String>, GrblError> {
        match self
            .exchange(line, self.options.reply_timeout, false)
            .await?
        {
            Outcome::Done(lines) => Ok(lines),
            Outcome::Reset => Err(GrblError::ResetDuring {
                port: self.port.clone(),
                line: line.to_string(),
            }),
        }
    }

    /// Sends `line` and waits for its answer. With `motion`, also polls the status while
    /// waiting, and takes an `<Alarm|…>` report as failure. Caller holds `commands`.
    pub(super) async fn exchange(
        &self,
        line: &str,
        timeout: Duration,
        motion: bool,
    ) -> Result<Outcome, GrblError> {
        let (tx, mut reply) = oneshot::channel();
        let mut rx = self.shared.state.subscribe();
        let (alarms, statuses) = {
            let s = rx.borrow_and_update();
            (s.alarms, s.statuses)
        };
        *lock(&self.shared.pending) = Some(Pending {
            reply: tx,
            lines: Vec::new(),
        });
        self.write(format!("{line}\n").as_bytes())?;
        let deadline = Instant::now() + timeout;
        let mut poll = tokio::time::interval(self.options.status_poll_interval);
        poll.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        poll.tick().await;
        let alarm = |code| GrblError::Alarm {
            port: self.port.clone(),
            code,
            during: line.to_string(),
        };
        let result = loop {
            tokio::select! {
                answer = &mut reply => break match answer {
                    Ok(Reply::Ok(lines)) => Ok(Outcome::Done(lines)),
                    Ok(Reply::Error(code)) => Err(GrblError::Command {
                        port: self.port.clone(),
                        line: line.to_string(),
                        code,
                    }),
                    Ok(Reply::Reset) => Ok(Outcome::Reset),
                    Err(_) => Err(self.disconnected()),
                },
                changed = rx.changed() => {
                    if changed.is_err() {
                        break Err(self.disconnected());
                    }
                    let s = rx.borrow_and_update().clone();
                    if s.disconnected {
                        break Err(self.disconnected());
                    }
                    if s.alarms != alarms {
                        break Err(alarm(s.alarm));
                    }
                    let in_alarm = s
                        .status
                        .as_ref()
                        .is_some_and(|r| r.state == MachineState::Alarm);
                    if motion && s.statuses != statuses && in_alarm {
                        break Err(alarm(s.alarm));
                    }
                }
                _ = poll.tick(), if motion => self.write(b"?")?,
                _ = tokio::time::sleep_until(deadline) => break Err(GrblError::NoAnswer {
                    port: self.port.clone(),
                    line: line.to_string(),
                    waited: timeout,
                }),
            }
        };
        if result.is_err() {
            // Whatever answer comes late must not be taken for the next line's.
            lock(&self.shared.pending).take();
        }
        result
    }
}
