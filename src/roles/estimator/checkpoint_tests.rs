//! The checkpoint's trust checks, on both learners' saved states (a
//! child of the estimator: it imports the checkpoint and both cores, so
//! the checkpoint module itself imports neither).
use std::os::unix::fs::PermissionsExt;

use nalgebra::DMatrix;
use rand::SeedableRng;

use super::checkpoint::*;
use super::counters::Counters;
use super::wire::LastState;
use crate::algorithm::Method;
use crate::algorithm::{Learner, LearnerConfig};
use crate::learn::Strategy;
use crate::math::scaled::ScaledVec;
use crate::roles::RateLimitedLog;
use crate::roles::estimator::bounded::BoundedCore;
use crate::roles::estimator::core::EstimatorCore;
use crate::roles::estimator::paper::{PaperState, Phase, Session};
use std::path::Path;
use std::time::Duration;

const P: usize = 2;
const R: usize = 1;

fn identity(strategy: Strategy) -> RunIdentity {
    RunIdentity {
        loop_name: "ck-test".into(),
        method: Method::Sf,
        episodes: 3,
        sigma: 1.0,
        horizon: 60,
        seed: 7,
        p: P,
        r: R,
        strategy,
    }
}

fn cfg(id: &RunIdentity, noise_floor: f64) -> LearnerConfig {
    id.learner_config(noise_floor)
}

/// A paper-schedule checkpoint as the estimator writes it, with some
/// rows fitted.
fn paper() -> Checkpoint<PaperState> {
    let id = identity(Strategy::paper());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(id.seed);
    let mut learner = Learner::new(
        cfg(&id, 0.01),
        &DMatrix::identity(P, P),
        &DMatrix::identity(R, R),
        &mut rng,
    )
    .unwrap();
    for t in 0..10u64 {
        let x = ScaledVec::from_plain(&[1.0 + t as f64, 0.5 * t as f64]);
        let y = ScaledVec::from_plain(&[2.0 - t as f64, 0.25]);
        learner.observe(t, &x, &y);
    }
    let state = PaperState {
        learner,
        session: Session {
            // Session ids are random 64-bit numbers.
            id: 0xF00D_0000_0000_0003,
            base: 40,
            t_floor: 0,
            first_id: 1,
            sent: 2,
            learned_sent: false,
        },
        phase: Phase::Exploring,
        last: Some(LastState {
            step: 50,
            session: 0xF00D_0000_0000_0003,
            applied_gain_id: 1,
            flags: 0,
            x: vec![0.5, -0.25],
        }),
        final_scheduled: None,
    };
    let counters = Counters {
        samples: 11,
        ..Counters::default()
    };
    Checkpoint::new(&id, state, &counters)
}

/// A bounded checkpoint as the estimator writes it, mid-exploration.
fn bounded() -> Checkpoint<BoundedCore> {
    let id = identity(Strategy::safe());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(id.seed);
    let learner = crate::learn::BoundedLearner::new(
        cfg(&id, 1.0),
        id.strategy,
        &DMatrix::identity(P, P),
        &DMatrix::identity(R, R),
        &mut rng,
    )
    .unwrap();
    let (mut core, g0) = BoundedCore::new(learner, 0xF00D, 10, 1, 100, 1000);
    let (mut counters, mut log) = (Counters::default(), RateLimitedLog::default());
    for step in 10..14u64 {
        let x = [1.0 + step as f64, 0.5];
        let applied = if step == 10 { 0 } else { g0.id };
        let msg = StateMsg::new(Header::new(P, R, step, 0, 0), 1, applied, 0xF00D, &x);
        core.on_state(&msg, &mut counters, &mut log);
    }
    counters.peak = 3.0;
    Checkpoint::new(&id, core, &counters)
}

use crate::protocol::{Header, StateMsg};

fn load<S: Restorable>(
    path: &Path,
    id: &RunIdentity,
) -> Result<Option<Checkpoint<S>>, CheckpointError> {
    Checkpoint::load(path, id, Duration::from_secs(60))
}

/// Writes `ck`, edits its JSON with `edit`, and loads it back.
fn edited<S: Restorable>(
    ck: &Checkpoint<S>,
    edit: impl FnOnce(&mut serde_json::Value),
) -> CheckpointError {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state.json");
    let mut v = serde_json::to_value(ck).unwrap();
    edit(&mut v);
    crate::files::write_private(&path, v.to_string().as_bytes()).unwrap();
    match load::<S>(&path, &ck.run) {
        Err(e) => e,
        Ok(_) => panic!("an edited checkpoint was accepted"),
    }
}

#[test]
fn a_checkpoint_of_this_build_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state.json");
    let ck = paper();
    ck.save(&path).unwrap();
    let meta = std::fs::metadata(&path).unwrap();
    assert_eq!(meta.permissions().mode() & 0o777, 0o600);
    let back = load::<PaperState>(&path, &ck.run)
        .unwrap()
        .expect("a checkpoint");
    assert_eq!(back.format_version, FORMAT_VERSION);
    assert_eq!(back.variant, "paper");
    assert_eq!(back.core.last, ck.core.last);
    assert_eq!(back.core.session.sent, 2);
    assert_eq!(back.counters.samples, 11);
    // The fitted statistics survive exactly.
    assert_eq!(
        serde_json::to_string(&back.core.learner).unwrap(),
        serde_json::to_string(&ck.core.learner).unwrap()
    );
    // One compact line of JSON, the version first.
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(
        text.starts_with("{\"format_version\":4,"),
        "{}",
        &text[..40]
    );
    assert!(!text.contains('\n'));
    // No file: nothing to resume, no error.
    assert!(
        load::<PaperState>(&dir.path().join("none.json"), &ck.run)
            .unwrap()
            .is_none()
    );
}

#[test]
fn a_checkpoint_of_another_version_is_refused_by_name() {
    let ck = paper();
    // 3: the build with two formats; 5: a later build.
    for old in [1, 2, 3, 5] {
        let e = edited(&ck, |v| v["format_version"] = old.into());
        assert!(
            matches!(&e, CheckpointError::Version { found, expected: FORMAT_VERSION, .. } if *found == format!("format version {old}")),
            "{e}"
        );
        assert!(e.to_string().contains("another build"), "{e}");
    }
    let e = edited(&ck, |v| {
        v.as_object_mut().unwrap().remove("format_version");
    });
    assert!(e.to_string().contains("no format version"), "{e}");
}

#[test]
fn non_finite_numbers_wrong_dimensions_and_bad_counts_are_refused() {
    let ck = paper();
    // JSON has no NaN: serde_json writes one as null, a hand-edited
    // file may hold the token itself.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state.json");
    let mut v = serde_json::to_value(&ck).unwrap();
    v["core"]["last"]["x"][0] = "@NAN@".into();
    let text = v.to_string().replace("\"@NAN@\"", "NaN");
    crate::files::write_private(&path, text.as_bytes()).unwrap();
    let e = load::<PaperState>(&path, &ck.run).expect_err("refused");
    assert!(matches!(e, CheckpointError::NonFinite { .. }), "{e}");
    assert!(e.to_string().contains("`NaN`"), "{e}");
    let e = edited(&ck, |v| v["core"]["last"]["x"][0] = serde_json::Value::Null);
    assert!(matches!(e, CheckpointError::NonFinite { .. }), "{e}");
    let text = serde_json::to_string(&ck)
        .unwrap()
        .replacen("\"sigma\":1.0", "\"sigma\":1e999", 1);
    crate::files::write_private(&path, text.as_bytes()).unwrap();
    let e = load::<PaperState>(&path, &ck.run).expect_err("refused");
    assert!(matches!(e, CheckpointError::NonFinite { .. }), "{e}");
    // Dimensions.
    let e = edited(&ck, |v| {
        v["core"]["last"]["x"]
            .as_array_mut()
            .unwrap()
            .push(1.0.into())
    });
    assert!(matches!(e, CheckpointError::Invalid { .. }), "{e}");
    assert!(e.to_string().contains("expected p = 2"), "{e}");
    let e = edited(&ck, |v| {
        v["core"]["phase"] = serde_json::json!({"Learned": {
            "gain": [1.0, 2.0, 3.0], "theta_hat": [], "learned_gain": [],
            "riccati_k": [], "estimated_rho": 0.5, "skipped_episodes": [],
            "predicted_rms_norm": null}})
    });
    assert!(e.to_string().contains("learned gain has 3 entries"), "{e}");
    let e = edited(&ck, |v| {
        v["core"]["learner"]["episodes"][1]["ls"]["r"]
            .as_array_mut()
            .unwrap()
            .pop();
    });
    assert!(e.to_string().contains("learner.episodes[1]"), "{e}");
    let e = edited(&ck, |v| {
        v["core"]["learner"]["gains"].as_array_mut().unwrap().pop();
    });
    assert!(
        e.to_string().contains("2 exploration gains for k = 3"),
        "{e}"
    );
    // Counts.
    let e = edited(&ck, |v| v["core"]["session"]["sent"] = 4.into());
    assert!(
        e.to_string().contains("session.sent = 4 exceeds k = 3"),
        "{e}"
    );
    let e = edited(&ck, |v| v["counters"]["lost_samples"] = u64::MAX.into());
    assert!(e.to_string().contains("counters.lost_samples"), "{e}");
    let e = edited(&ck, |v| {
        v["core"]["learner"]["episodes"][0]["ls"]["rows"] = 1000.into()
    });
    assert!(
        e.to_string().contains("1000 pairs in an episode of 20"),
        "{e}"
    );
    let e = edited(&ck, |v| v["counters"]["peak"] = (-1.0).into());
    assert!(matches!(e, CheckpointError::NonFinite { .. }), "{e}");
}

#[test]
fn another_run_or_an_old_checkpoint_is_refused() {
    let ck = paper();
    let e = edited(&ck, |v| v["run"]["seed"] = 8.into());
    assert!(matches!(e, CheckpointError::Foreign { .. }), "{e}");
    assert!(e.to_string().contains("seed 8"), "{e}");
    let e = edited(&ck, |v| v["written_ns"] = 0.into());
    assert!(matches!(e, CheckpointError::Stale { .. }), "{e}");
    let e = edited(&ck, |v| v["core"]["learner"]["cfg"]["sigma"] = 2.0.into());
    assert!(e.to_string().contains("sigma = 2"), "{e}");
}

#[test]
fn group_or_world_writable_links_and_foreign_owners_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state.json");
    let ck = paper();
    ck.save(&path).unwrap();
    let load = |p: &Path| load::<PaperState>(p, &ck.run);
    for mode in [0o620, 0o602, 0o666] {
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        let e = load(&path).expect_err("refused");
        assert!(
            matches!(e, CheckpointError::Writable { .. }),
            "{mode:o}: {e}"
        );
    }
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
    assert!(load(&path).unwrap().is_some(), "readable by others is fine");
    let link = dir.path().join("link.json");
    std::os::unix::fs::symlink(&path, &link).unwrap();
    let e = load(&link).expect_err("refused");
    assert!(matches!(e, CheckpointError::Symlink { .. }), "{e}");
    let e = load(dir.path()).expect_err("refused");
    assert!(matches!(e, CheckpointError::NotRegular { .. }), "{e}");
    if crate::files::current_uid() == 0 {
        std::os::unix::fs::chown(&path, Some(65534), None).unwrap();
        let e = load(&path).expect_err("refused");
        assert!(
            matches!(e, CheckpointError::Owner { owner: 65534, .. }),
            "{e}"
        );
    }
}

#[test]
fn a_link_at_the_temp_name_is_not_followed_when_saving() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state.json");
    let victim = dir.path().join("victim");
    std::fs::write(&victim, "precious").unwrap();
    std::os::unix::fs::symlink(&victim, crate::files::temp_path_for(&path)).unwrap();
    let ck = paper();
    ck.save(&path).unwrap();
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    assert!(load::<PaperState>(&path, &ck.run).unwrap().is_some());
}

#[test]
fn a_bounded_checkpoint_round_trips_exactly_and_each_learner_refuses_the_others() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state.json");
    let ck = bounded();
    ck.save(&path).unwrap();
    let meta = std::fs::metadata(&path).unwrap();
    assert_eq!(meta.permissions().mode() & 0o777, 0o600);
    let back = load::<BoundedCore>(&path, &ck.run)
        .unwrap()
        .expect("a checkpoint");
    // The whole state machine survives exactly (an infinite minimum
    // of the recovery, written as null, included).
    assert_eq!(
        serde_json::to_string(&back.core).unwrap(),
        serde_json::to_string(&ck.core).unwrap()
    );
    assert_eq!(back.core.learner().rows(), 3);
    assert_eq!(back.counters.peak, 3.0);
    // Each estimator refuses the other's variant by name.
    let e = load::<PaperState>(&path, &ck.run).expect_err("the paper's estimator refuses it");
    assert!(matches!(e, CheckpointError::Foreign { .. }), "{e}");
    assert!(
        e.to_string()
            .contains("bounded exploration (--exploration bounded)"),
        "{e}"
    );
    let p = paper();
    p.save(&path).unwrap();
    let e = load::<BoundedCore>(&path, &ck.run).expect_err("refused");
    assert!(
        e.to_string()
            .contains("the paper's schedule (--exploration paper)"),
        "{e}"
    );
}

#[test]
fn a_bounded_checkpoint_of_another_version_run_or_learner_is_refused() {
    let ck = bounded();
    for old in [1, 2, 3, 5] {
        let e = edited(&ck, |v| v["format_version"] = old.into());
        assert!(matches!(e, CheckpointError::Version { .. }), "{e}");
        assert!(
            e.to_string().contains(&format!("format version {old}")),
            "{e}"
        );
    }
    let e = edited(&ck, |v| v["run"]["seed"] = 8.into());
    assert!(matches!(e, CheckpointError::Foreign { .. }), "{e}");
    let other = RunIdentity {
        strategy: Strategy {
            commit: crate::learn::Commit::Schedule,
            ..ck.run.strategy
        },
        ..ck.run.clone()
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state.json");
    ck.save(&path).unwrap();
    let e = load::<BoundedCore>(&path, &other).expect_err("refused");
    assert!(
        e.to_string().contains("bounded/pooled/confidence learner"),
        "{e}"
    );
    let e = edited(&ck, |v| v["written_ns"] = 0.into());
    assert!(matches!(e, CheckpointError::Stale { .. }), "{e}");
}

#[test]
fn a_bounded_checkpoint_with_bad_numbers_or_indices_is_refused() {
    let ck = bounded();
    let e = edited(&ck, |v| {
        v["core"]["learner"]["gains"][0]["gain"][0][0] = serde_json::Value::Null
    });
    assert!(matches!(e, CheckpointError::NonFinite { .. }), "{e}");
    let e = edited(&ck, |v| v["core"]["learner"]["current"] = 5.into());
    assert!(matches!(e, CheckpointError::Invalid { .. }), "{e}");
    assert!(e.to_string().contains("current gain 5 of 1"), "{e}");
    let e = edited(&ck, |v| v["core"]["learner"]["phase"] = "learned".into());
    assert!(e.to_string().contains("phase learned"), "{e}");
    let e = edited(&ck, |v| {
        v["core"]["learner"]["pooled"]["r"]
            .as_array_mut()
            .unwrap()
            .pop();
    });
    assert!(e.to_string().contains("learner.pooled"), "{e}");
    let e = edited(&ck, |v| v["core"]["learner"]["deadline"] = 7.into());
    assert!(e.to_string().contains("deadline 7"), "{e}");
    let e = edited(&ck, |v| v["core"]["first_id"] = 0.into());
    assert!(e.to_string().contains("first_id = 0"), "{e}");
    let e = edited(&ck, |v| v["core"]["first_id"] = u64::MAX.into());
    assert!(e.to_string().contains("out of range"), "{e}");
    let e = edited(&ck, |v| v["counters"]["peak"] = (-1.0).into());
    assert!(matches!(e, CheckpointError::NonFinite { .. }), "{e}");
    let e = edited(&ck, |v| {
        v["core"]["last"]["x"]
            .as_array_mut()
            .unwrap()
            .push(1.0.into())
    });
    assert!(e.to_string().contains("expected p = 2"), "{e}");
}
