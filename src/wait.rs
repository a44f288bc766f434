//! How each side of the loop waits: the one place that owns the spin,
//! event and adaptive strategies ([`WaitStrategy`]).
//!
//! - [`StateWaiter`]: the controller, between two states. Spin polls
//!   without pause; event blocks on `state.event`; adaptive sleeps until
//!   shortly before the next state is due on the plant's tick grid, spins
//!   through the due time (plus a late budget), then blocks on the event.
//! - [`InputWaiter`]: a plant, between publishing `x(t)` and its deadline.
//!   It spins for a budget, then (adaptive) wakes a controller that went to
//!   sleep, then blocks on `input.event` with `ppoll` until shortly before
//!   the deadline and spins the rest (wake-ups overshoot by tens of
//!   microseconds on a VM).
//!
//! The decisions ([`StateWaiter::action`], [`InputWait::next`]) are pure
//! and unit-tested; the `wait` methods only carry them out.

use std::time::Duration;

use crate::clock::now_ns;
use crate::config::WaitStrategy;
use crate::transport::{Listener, TransportError};

/// What the controller does while no state is waiting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StateWait {
    /// Poll again at once.
    Spin,
    /// Sleep until this CLOCK_MONOTONIC time (the state is not due yet).
    SleepUntil(u64),
    /// Block on the state event, at most this long.
    Block(Duration),
}

/// Longest single block on an event; the caller's housekeeping (liveness,
/// stop requests, gain polls) runs at least this often.
pub const EVENT_WAIT: Duration = Duration::from_millis(10);

/// The controller's wait for the next state.
#[derive(Debug, Clone)]
pub struct StateWaiter {
    strategy: WaitStrategy,
    wake_margin_ns: u64,
    late_budget_ns: u64,
    /// The plant's tick grid as (step, time): samples are published at or
    /// after their tick, never before, so the earliest phase seen is the grid.
    grid: Option<(u64, u64)>,
    expected_next: Option<u64>,
    /// The last [`DELAY_WINDOW`] arrival delays (arrival here minus the
    /// state's timestamp, in this process's clock minus the plant's), and
    /// their median: where on this side the grid's states really arrive.
    delays: [i64; DELAY_WINDOW],
    delays_seen: usize,
    delay: i64,
}

/// Arrival delays the controller's wait keeps; their median is refreshed
/// once per window.
pub const DELAY_WINDOW: usize = 16;

impl StateWaiter {
    /// Adaptive: wake `wake_margin_ns` before the next state is due and
    /// spin until `late_budget_ns` after it before blocking.
    pub fn new(strategy: WaitStrategy, wake_margin_ns: u64, late_budget_ns: u64) -> Self {
        StateWaiter {
            strategy,
            wake_margin_ns,
            late_budget_ns,
            grid: None,
            expected_next: None,
            delays: [0; DELAY_WINDOW],
            delays_seen: 0,
            delay: 0,
        }
    }

    /// Whether the idle loop's housekeeping (~0.15 us) runs on idle
    /// iteration `idle`: while spinning only every 64th (~10 us), else always.
    pub fn housekeeping_due(&self, idle: u32) -> bool {
        self.strategy != WaitStrategy::Spin || idle % 64 == 1
    }

    /// A state of `step` published at `ts` (the plant's clock), period
    /// `period_ns`, that arrived here at `arrived` (this clock): updates the
    /// grid, the arrival delay and the time the next state is due here.
    ///
    /// The delay is the median of the last [`DELAY_WINDOW`] arrivals
    /// relative to their timestamps, refreshed once per window: a few
    /// microseconds in one domain, a zenoh leg (and the two hosts' clock
    /// offset) across a bridge, where a wait on the plant's grid alone
    /// spun before the state could arrive and then blocked.
    pub fn on_state(&mut self, step: u64, ts: u64, period_ns: u64, arrived: u64) {
        let period = period_ns.max(1);
        self.grid = match self.grid {
            Some((gs, gt)) if step > gs => Some((step, (gt + (step - gs) * period).min(ts))),
            _ => Some((step, ts)),
        };
        self.delays[self.delays_seen % DELAY_WINDOW] = arrived as i64 - ts as i64;
        self.delays_seen += 1;
        if self.delays_seen % DELAY_WINDOW == 0 || self.delays_seen < DELAY_WINDOW {
            let n = self.delays_seen.min(DELAY_WINDOW);
            let mut d = self.delays;
            let d = &mut d[..n];
            d.sort_unstable();
            self.delay = d[n / 2];
        }
        let delay = self.delay;
        self.expected_next = self
            .grid
            .map(|(_, t)| (t as i64 + period as i64 + delay).max(0) as u64);
    }

    /// A new plant session has its own grid (and perhaps its own host).
    pub fn forget_grid(&mut self) {
        self.grid = None;
        self.delays_seen = 0;
        self.delay = 0;
    }

    /// The arrival delay in use (ns; this clock minus the plant's).
    pub fn arrival_delay_ns(&self) -> i64 {
        self.delay
    }

    /// When the next state is due, if known.
    pub fn expected_next(&self) -> Option<u64> {
        self.expected_next
    }

    /// What to do at `now` while no state is waiting.
    pub fn action(&self, now: u64) -> StateWait {
        match self.strategy {
            WaitStrategy::Spin => StateWait::Spin,
            WaitStrategy::Event => StateWait::Block(EVENT_WAIT),
            WaitStrategy::Adaptive => match self.expected_next {
                Some(due) if now + self.wake_margin_ns < due => {
                    StateWait::SleepUntil(due - self.wake_margin_ns)
                }
                Some(due) if now < due + self.late_budget_ns => StateWait::Spin,
                _ => StateWait::Block(EVENT_WAIT),
            },
        }
    }

    /// Carries out [`Self::action`] now.
    pub fn wait(&self, listener: &Listener) -> Result<(), TransportError> {
        match self.action(now_ns()) {
            StateWait::Spin => std::hint::spin_loop(),
            // A sleep the plant's tick notification can end early
            // ([`InputWaiter::notifies_before_tick`]).
            StateWait::SleepUntil(t) => {
                listener.wait_until(t)?;
            }
            StateWait::Block(d) => {
                listener.wait(d)?;
            }
        }
        Ok(())
    }
}

/// What a plant does while `u(t)` has not come.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputAction {
    /// The deadline has passed: a miss.
    Expired,
    /// Poll again at once.
    Spin,
    /// Notify `state.event` once (wakes a controller that blocked), then poll.
    WakeController,
    /// Block on `input.event` until this time (then poll).
    BlockUntil(u64),
}

/// How a plant waits for its input; see the module docs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputWaiter {
    strategy: WaitStrategy,
    spin_budget_ns: u64,
    /// A block ends this long before the deadline; the rest is spun.
    wake_early_ns: u64,
    /// A single block lasts at most this long (polls in case the
    /// controller does not notify).
    max_block_ns: u64,
}

/// How long before the deadline the built-in plant's blocking wait ends:
/// ppoll wake-ups overshoot by 25-60 us here, 100 us at p99.
pub const BUILTIN_WAKE_EARLY_NS: u64 = 120_000;

impl InputWaiter {
    /// The built-in plant: spin for the whole tick (`spin`), block at once
    /// (`event`, the state was notified), or spin `spin_budget_ns` and then
    /// wake the controller and block (`adaptive`).
    pub fn builtin(strategy: WaitStrategy, spin_budget_ns: u64) -> Self {
        InputWaiter {
            strategy,
            spin_budget_ns,
            wake_early_ns: BUILTIN_WAKE_EARLY_NS,
            max_block_ns: u64::MAX,
        }
    }

    /// [`crate::plant_api`]'s plants (they notify every state): spin 50 us,
    /// then block in slices of at most 1 ms until 100 us before the deadline.
    pub fn external() -> Self {
        InputWaiter {
            strategy: WaitStrategy::Event,
            spin_budget_ns: 50_000,
            wake_early_ns: 100_000,
            max_block_ns: 1_000_000,
        }
    }

    /// Whether the plant notifies `state.event` after every state: with
    /// `event` (the controller blocks on it), not with `spin` (it polls)
    /// nor `adaptive` (it sleeps to the state's due time; the plant wakes
    /// it only if the input is late, [`InputAction::WakeController`]).
    pub fn notifies_each_state(&self) -> bool {
        self.strategy == WaitStrategy::Event
    }

    /// Whether the plant notifies `state.event` when it wakes for a tick,
    /// before it spins to the tick and publishes: with `adaptive`, so a
    /// controller whose own timer wake-up is late is woken by the plant's.
    pub fn notifies_before_tick(&self) -> bool {
        self.strategy == WaitStrategy::Adaptive
    }

    /// Starts the wait of one step: `x(t)` published at `pub_ts`.
    pub fn begin(&self, pub_ts: u64, deadline: u64) -> InputWait {
        let spin_until = match self.strategy {
            WaitStrategy::Spin => deadline,
            WaitStrategy::Event if self.max_block_ns == u64::MAX => pub_ts,
            _ => (pub_ts + self.spin_budget_ns).min(deadline),
        };
        InputWait {
            spin_until,
            deadline,
            wake_early_ns: self.wake_early_ns,
            max_block_ns: self.max_block_ns,
            must_wake: self.strategy == WaitStrategy::Adaptive,
        }
    }
}

/// One step's wait for its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputWait {
    spin_until: u64,
    deadline: u64,
    wake_early_ns: u64,
    max_block_ns: u64,
    must_wake: bool,
}

impl InputWait {
    /// What to do at `now` (no input yet).
    pub fn next(&mut self, now: u64) -> InputAction {
        if now >= self.deadline {
            return InputAction::Expired;
        }
        if now < self.spin_until {
            return InputAction::Spin;
        }
        if std::mem::take(&mut self.must_wake) {
            return InputAction::WakeController;
        }
        let wake = self.deadline.saturating_sub(self.wake_early_ns);
        if now < wake {
            InputAction::BlockUntil(wake.min(now.saturating_add(self.max_block_ns)))
        } else {
            InputAction::Spin
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const US: u64 = 1_000;

    #[test]
    fn adaptive_sleeps_to_the_due_time_spins_through_it_then_blocks() {
        let mut w = StateWaiter::new(WaitStrategy::Adaptive, 150 * US, 300 * US);
        assert_eq!(w.action(0), StateWait::Block(EVENT_WAIT), "no grid yet");
        w.on_state(10, 1_000 * US, 1_000 * US, 1_000 * US);
        assert_eq!(w.expected_next(), Some(2_000 * US));
        assert_eq!(w.action(1_100 * US), StateWait::SleepUntil(1_850 * US));
        assert_eq!(w.action(1_900 * US), StateWait::Spin);
        assert_eq!(w.action(2_299 * US), StateWait::Spin);
        assert_eq!(w.action(2_300 * US), StateWait::Block(EVENT_WAIT));
    }

    #[test]
    fn the_grid_keeps_the_earliest_phase_seen() {
        let mut w = StateWaiter::new(WaitStrategy::Adaptive, 0, 0);
        w.on_state(1, 1_050 * US, 1_000 * US, 1_050 * US); // published 50 us late
        w.on_state(2, 2_010 * US, 1_000 * US, 2_010 * US); // 10 us late: the better phase
        assert_eq!(w.expected_next(), Some(3_010 * US));
        w.on_state(3, 3_200 * US, 1_000 * US, 3_200 * US); // late again: grid stays
        assert_eq!(w.expected_next(), Some(4_010 * US));
        w.forget_grid();
        w.on_state(0, 7_000 * US, 1_000 * US, 7_000 * US);
        assert_eq!(w.expected_next(), Some(8_000 * US), "a new session's grid");
    }

    /// Across a bridge the states arrive a zenoh leg after their
    /// timestamps (and in another host's clock): the wait moves to where
    /// they arrive, by the median of the recent delays, so one outlier
    /// does not move it.
    #[test]
    fn adaptive_waits_where_the_states_arrive_not_where_they_were_published() {
        let mut w = StateWaiter::new(WaitStrategy::Adaptive, 150 * US, 100 * US);
        for step in 0..20u64 {
            let ts = 1_000 * US * (step + 1);
            let late = if step == 7 { 5_000 * US } else { 130 * US };
            w.on_state(step, ts, 1_000 * US, ts + late);
        }
        assert_eq!(w.arrival_delay_ns(), (130 * US) as i64);
        // The next state is published at 21 ms and arrives at 21.13 ms.
        assert_eq!(w.expected_next(), Some(21_130 * US));
        assert_eq!(w.action(20_500 * US), StateWait::SleepUntil(20_980 * US));
        assert_eq!(w.action(21_200 * US), StateWait::Spin);
        // A clock 1 s behind the plant's: the same wait in this clock.
        let mut b = StateWaiter::new(WaitStrategy::Adaptive, 150 * US, 100 * US);
        let offset = 1_000_000 * US;
        for step in 0..16u64 {
            let ts = offset + 1_000 * US * (step + 1);
            b.on_state(step, ts, 1_000 * US, ts + 130 * US - offset);
        }
        assert_eq!(b.expected_next(), Some(17_130 * US));
        b.forget_grid();
        assert_eq!(
            b.arrival_delay_ns(),
            0,
            "a new session learns its delay again"
        );
    }

    #[test]
    fn spin_and_event_do_what_they_say() {
        let spin = StateWaiter::new(WaitStrategy::Spin, 0, 0);
        assert_eq!(spin.action(0), StateWait::Spin);
        assert!(spin.housekeeping_due(1) && !spin.housekeeping_due(2));
        let event = StateWaiter::new(WaitStrategy::Event, 0, 0);
        assert_eq!(event.action(0), StateWait::Block(EVENT_WAIT));
        assert!(event.housekeeping_due(2));
    }

    #[test]
    fn the_builtin_plant_spins_wakes_the_controller_once_then_blocks() {
        let deadline = 1_000 * US;
        let mut w = InputWaiter::builtin(WaitStrategy::Adaptive, 30 * US).begin(0, deadline);
        assert_eq!(w.next(10 * US), InputAction::Spin);
        assert_eq!(w.next(40 * US), InputAction::WakeController);
        assert_eq!(
            w.next(41 * US),
            InputAction::BlockUntil(deadline - BUILTIN_WAKE_EARLY_NS)
        );
        assert_eq!(w.next(deadline - 50 * US), InputAction::Spin);
        assert_eq!(w.next(deadline), InputAction::Expired);
        let mut spin = InputWaiter::builtin(WaitStrategy::Spin, 30 * US).begin(0, deadline);
        assert_eq!(spin.next(999 * US), InputAction::Spin);
        let mut event = InputWaiter::builtin(WaitStrategy::Event, 30 * US).begin(0, deadline);
        assert_eq!(
            event.next(1),
            InputAction::BlockUntil(deadline - BUILTIN_WAKE_EARLY_NS)
        );
    }

    #[test]
    fn only_event_waits_notify_each_state() {
        assert!(InputWaiter::builtin(WaitStrategy::Event, 0).notifies_each_state());
        assert!(!InputWaiter::builtin(WaitStrategy::Spin, 0).notifies_each_state());
        assert!(!InputWaiter::builtin(WaitStrategy::Adaptive, 0).notifies_each_state());
        assert!(InputWaiter::external().notifies_each_state());
    }

    #[test]
    fn only_the_adaptive_builtin_plant_wakes_the_controller_before_its_tick() {
        assert!(InputWaiter::builtin(WaitStrategy::Adaptive, 0).notifies_before_tick());
        assert!(!InputWaiter::builtin(WaitStrategy::Spin, 0).notifies_before_tick());
        assert!(!InputWaiter::builtin(WaitStrategy::Event, 0).notifies_before_tick());
        assert!(!InputWaiter::external().notifies_before_tick());
    }

    #[test]
    fn a_wake_up_before_the_margin_sleeps_again_one_inside_it_spins() {
        // The plant's tick notification comes at (due - margin) or later:
        // the controller spins; an older notification (one left from a
        // late step) ends the sleep early, and it sleeps again.
        let mut w = StateWaiter::new(WaitStrategy::Adaptive, 150 * US, 300 * US);
        w.on_state(1, 1_000 * US, 1_000 * US, 1_000 * US);
        assert_eq!(w.action(1_200 * US), StateWait::SleepUntil(1_850 * US));
        assert_eq!(w.action(1_850 * US), StateWait::Spin);
        assert_eq!(w.action(1_990 * US), StateWait::Spin);
    }

    #[test]
    fn external_plants_block_in_slices_of_a_millisecond() {
        let deadline = 5_000 * US;
        let mut w = InputWaiter::external().begin(0, deadline);
        assert_eq!(w.next(49 * US), InputAction::Spin);
        assert_eq!(w.next(50 * US), InputAction::BlockUntil(1_050 * US));
        assert_eq!(w.next(4_500 * US), InputAction::BlockUntil(4_900 * US));
        assert_eq!(w.next(4_950 * US), InputAction::Spin);
    }
}
