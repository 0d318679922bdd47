//! The GRBL turntable driver against the fake GRBL when the cable is pulled mid-scan (with and
//! without the board losing power), when GRBL restarts with the port open, when a table without
//! homing switches is resumed, and when the firmware is FluidNC.

use rig::Turntable;
use rig::grbl::{GrblError, GrblFirmware, GrblOptions, GrblTurntable};
use sim::grbl::{FakeGrbl, FakeGrblConfig, Personality};
use std::time::{Duration, Instant};

/// 100 steps per degree; 100°/s, 200°/s²: half a turn takes about 2.3 s.
fn config() -> FakeGrblConfig {
    FakeGrblConfig {
        steps_per_degree: 100.0,
        max_rate: 6_000.0,
        acceleration: 200.0,
        homing_seek_rate: 6_000.0,
        ..FakeGrblConfig::default()
    }
}

fn start(config: FakeGrblConfig) -> FakeGrbl {
    FakeGrbl::start(config).expect("a pseudo-terminal for the fake GRBL")
}

fn options() -> GrblOptions {
    GrblOptions {
        reconnect_backoff: Duration::from_millis(50),
        ..GrblOptions::default()
    }
}

async fn connect(fake: &FakeGrbl, options: GrblOptions) -> GrblTurntable {
    let port = fake.path().to_str().unwrap().parse().unwrap();
    GrblTurntable::connect(port, options)
        .await
        .expect("GRBL banner and settings")
}

fn grbl(error: rig::HardwareError) -> GrblError {
    error
        .downcast::<GrblError>()
        .unwrap_or_else(|other| panic!("not a GRBL error: {other}"))
}

async fn wait_until_moving(fake: &FakeGrbl) {
    let deadline = Instant::now() + Duration::from_secs(3);
    while !fake.status().moving {
        assert!(Instant::now() < deadline, "the fake never started moving");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

fn start_move(
    rig: &GrblTurntable,
    degrees: f64,
) -> tokio::task::JoinHandle<Result<f64, rig::HardwareError>> {
    let rig = rig.clone();
    tokio::spawn(async move { rig.move_to(degrees.to_radians()).await })
}

fn count(fake: &FakeGrbl, line: &str) -> usize {
    fake.received_lines().iter().filter(|l| *l == line).count()
}

fn assert_at(actual: f64, expected: f64, what: &str) {
    assert!(
        (actual - expected).abs() <= 0.011,
        "{what}: {actual}° is not {expected}°"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cable_pulled_mid_move_with_the_board_powered_finishes_the_move_without_rehoming() {
    let fake = start(config());
    let rig = connect(&fake, options()).await;
    rig.home().await.unwrap();
    rig.move_to(30f64.to_radians()).await.unwrap();
    let moving = start_move(&rig, 180.0);
    wait_until_moving(&fake).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    fake.pull_cable(Duration::from_millis(600), false);
    let reached = moving
        .await
        .unwrap()
        .expect("the move survives the cable pull");
    assert_at(reached.to_degrees(), 180.0, "reported");
    let status = fake.status();
    assert_at(status.work_position, 180.0, "work position");
    assert_at(status.table_position, 180.0, "table");
    assert_eq!(rig.reconnects(), 1);
    assert_eq!(rig.reference_lost(), None);
    // The reference was carried over (G92 restored after the flushing reset), not re-declared.
    assert_eq!(count(&fake, "G92 X0"), 1, "{:?}", fake.received_lines());
    rig.move_to(90f64.to_radians()).await.unwrap();
    assert_at(
        fake.status().table_position,
        90.0,
        "table after the next move",
    );

    // Pulled while idle: reading the angle reopens the port and finds the table where it was.
    fake.pull_cable(Duration::from_millis(300), false);
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert_at(
        rig.angle().await.unwrap().to_degrees(),
        90.0,
        "angle after an idle pull",
    );
    assert_eq!(rig.reconnects(), 2);
    assert_eq!(rig.reference_lost(), None);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_homing_table_that_lost_power_with_the_cable_is_rehomed_before_the_move_goes_on() {
    let fake = start(FakeGrblConfig {
        homing_enabled: true,
        ..config()
    });
    let rig = connect(&fake, options()).await;
    rig.home().await.unwrap();
    assert_eq!(count(&fake, "$H"), 1);
    let moving = start_move(&rig, 200.0);
    wait_until_moving(&fake).await;
    tokio::time::sleep(Duration::from_millis(400)).await;
    fake.pull_cable(Duration::from_millis(500), true);
    let reached = moving.await.unwrap().expect("re-homed and moved");
    assert_at(reached.to_degrees(), 200.0, "reported");
    assert_eq!(count(&fake, "$H"), 2, "re-homed after the restart");
    assert_at(fake.status().table_position, 200.0, "table");
    assert_eq!(rig.reconnects(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_table_without_homing_that_lost_power_is_refused_until_the_operator_confirms_its_angle() {
    let fake = start(config());
    let rig = connect(&fake, options()).await;
    rig.home().await.unwrap();
    let moving = start_move(&rig, 160.0);
    wait_until_moving(&fake).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    fake.pull_cable(Duration::from_millis(400), true);
    let error = grbl(moving.await.unwrap().expect_err("the position is lost"));
    let text = error.to_string();
    assert!(matches!(error, GrblError::ReferenceLost { .. }), "{text}");
    assert!(
        text.contains(&fake.path().display().to_string())
            && text.contains("no homing switches")
            && text.contains("assume_position_deg")
            && text.contains("offset every view"),
        "{text}"
    );
    assert!(rig.reference_lost().is_some());
    // Still refused on the next try: nothing was silently declared zero.
    let again = grbl(rig.move_to(90f64.to_radians()).await.unwrap_err());
    assert!(matches!(again, GrblError::ReferenceLost { .. }), "{again}");
    let stands = fake.status().table_position;
    assert!(
        stands > 1.0 && stands < 159.0,
        "stopped mid-move at {stands}°"
    );
    // The operator reads the angle off the table and confirms it.
    rig.confirm_position_deg(stands);
    let reached = rig.move_to(90f64.to_radians()).await.unwrap();
    assert_at(reached.to_degrees(), 90.0, "reported");
    assert_at(fake.status().table_position, 90.0, "table");
    assert_eq!(rig.reference_lost(), None);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn resuming_on_a_table_without_homing_is_refused_unless_its_position_is_confirmed() {
    // The interrupted scan left the table at 37.5° from its index mark.
    let left_at = FakeGrblConfig {
        start_position: 37.5,
        ..config()
    };
    let fake = start(left_at.clone());
    let resumed = GrblOptions {
        resumed: true,
        ..options()
    };
    let rig = connect(&fake, resumed.clone()).await;
    let error = grbl(rig.home().await.unwrap_err());
    assert!(matches!(error, GrblError::ReferenceLost { .. }), "{error}");
    assert!(
        error.to_string().contains("resumes an interrupted scan"),
        "{error}"
    );
    assert!(rig.move_to(0.0).await.is_err());
    assert_at(fake.status().table_position, 37.5, "nothing moved");
    drop(rig);
    drop(fake);

    let fake = start(left_at);
    let rig = connect(
        &fake,
        GrblOptions {
            assume_position_deg: Some(37.5),
            ..resumed
        },
    )
    .await;
    rig.home().await.unwrap();
    rig.move_to(90f64.to_radians()).await.unwrap();
    assert_at(fake.status().table_position, 90.0, "table");
    rig.move_to(0.0).await.unwrap();
    assert_at(fake.status().table_position, 0.0, "index mark");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_with_the_port_open_is_noticed_and_rehomed() {
    let fake = start(FakeGrblConfig {
        homing_enabled: true,
        ..config()
    });
    let rig = connect(&fake, options()).await;
    rig.home().await.unwrap();
    rig.move_to(45f64.to_radians()).await.unwrap();
    fake.power_cycle();
    tokio::time::sleep(Duration::from_millis(50)).await;
    rig.move_to(120f64.to_radians()).await.unwrap();
    assert_eq!(count(&fake, "$H"), 2);
    assert_at(fake.status().table_position, 120.0, "table");
    assert_eq!(rig.reconnects(), 0);

    // Without homing switches the same restart is refused.
    let fake = start(config());
    let rig = connect(&fake, options()).await;
    rig.home().await.unwrap();
    rig.move_to(45f64.to_radians()).await.unwrap();
    fake.power_cycle();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let error = grbl(rig.move_to(120f64.to_radians()).await.unwrap_err());
    assert!(matches!(error, GrblError::ReferenceLost { .. }), "{error}");
    assert!(error.to_string().contains("banner"), "{error}");
    assert_at(fake.status().table_position, 45.0, "not moved");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_port_that_stays_gone_fails_naming_it_after_bounded_retries() {
    let fake = start(config());
    let rig = connect(
        &fake,
        GrblOptions {
            reconnect_attempts: 3,
            ..options()
        },
    )
    .await;
    rig.home().await.unwrap();
    fake.pull_cable(Duration::from_secs(60), false);
    tokio::time::sleep(Duration::from_millis(50)).await;
    let started = Instant::now();
    let error = grbl(rig.move_to(1.0).await.unwrap_err());
    let text = error.to_string();
    assert!(
        matches!(error, GrblError::ReconnectFailed { attempts: 3, .. }),
        "{text}"
    );
    assert!(
        text.contains(&fake.path().display().to_string()) && text.contains("cable"),
        "{text}"
    );
    // 50 + 100 + 200 ms of pauses plus three failed opens: bounded, not the 60 s outage.
    assert!(
        started.elapsed() < Duration::from_secs(10),
        "{:?}",
        started.elapsed()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fluidnc_is_driven_like_grbl() {
    let fake = start(FakeGrblConfig {
        personality: Personality::FluidNc,
        homing_enabled: true,
        ..config()
    });
    let rig = connect(&fake, options()).await;
    assert_eq!(
        rig.firmware(),
        &GrblFirmware::FluidNc {
            version: "v3.9.1".into()
        }
    );
    assert!(rig.banner().unwrap().contains("FluidNC"));
    let settings = rig.settings();
    assert!(settings.homing_enabled);
    assert_eq!(settings.steps_per_rev(), 36_000);
    assert!(
        !settings.all.contains_key(&25),
        "FluidNC lists no homing rates"
    );
    // Its homing lock is ALARM:14, which homing clears.
    rig.home().await.unwrap();
    assert_eq!(count(&fake, "$H"), 1);
    let reached = rig.move_to(90f64.to_radians()).await.unwrap();
    assert_at(reached.to_degrees(), 90.0, "reported");
    assert_at(fake.status().table_position, 90.0, "table");
    // A cable pull that costs it power: re-homed, then on to the target.
    let moving = start_move(&rig, 270.0);
    wait_until_moving(&fake).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    fake.pull_cable(Duration::from_millis(400), true);
    moving.await.unwrap().expect("re-homed and moved");
    assert_eq!(count(&fake, "$H"), 2);
    assert_at(fake.status().table_position, 270.0, "table");

    // Plain GRBL is still told apart.
    let fake = start(config());
    let rig = connect(&fake, options()).await;
    assert_eq!(
        rig.firmware(),
        &GrblFirmware::Grbl {
            version: "1.1h".into()
        }
    );
}
