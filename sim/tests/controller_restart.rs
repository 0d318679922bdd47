//! The host driver against a simulated controller that restarts mid-scan (reset, watchdog) or
//! is swapped for another board behind the same port.

use firmware_protocol::ControllerConfig;
use rig::{ControllerError, ControllerOptions, LightArray, LinkEvent, SerialController, Turntable};
use sim::{FaultInjection, SimController, SimControllerConfig};
use std::time::Duration;

/// A slow turntable, homed: half a turn (18 000 steps) takes about 2 s.
async fn homed_slow_rig() -> (SimController, SerialController) {
    let sim = SimController::start(SimControllerConfig {
        controller: ControllerConfig {
            led_count: 96,
            steps_per_rev: 36_000,
            max_speed_steps_per_s: 10_000,
            accel_steps_per_s2: 40_000,
            ..ControllerConfig::default()
        },
        faults: FaultInjection::default(),
        link_dir: None,
    })
    .expect("a pseudo-terminal for the simulated controller");
    let port = sim.path().to_str().unwrap().parse().unwrap();
    let rig = SerialController::connect(port, ControllerOptions::default())
        .await
        .expect("handshake");
    Turntable::home(&rig).await.unwrap();
    (sim, rig)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_controller_reset_mid_scan_is_noticed_and_the_next_move_rehomes() {
    let (sim, rig) = homed_slow_rig().await;
    rig.move_to_steps(9_000).await.unwrap();
    rig.set_light(5, 3000).await.unwrap();
    let mut events = rig.subscribe();
    sim.restart();
    // The restarted firmware refuses the command until greeted; the driver greets it again.
    rig.set_light(6, 3000)
        .await
        .expect("executed after greeting again");
    assert_eq!(rig.restarts(), 1);
    assert_eq!(LightArray::restarts(&rig), 1, "the sequencer's view of it");
    assert_eq!(rig.identity().unwrap().boot_count, 2);
    let mut announced = false;
    while let Ok(event) = events.try_recv() {
        announced |= matches!(event, LinkEvent::Restarted { boot_count: 2 });
    }
    assert!(announced);
    assert!(sim.inspect(|c| !c.is_homed() && c.led_levels()[5] == 0 && c.led_levels()[6] == 3000));
    assert_eq!(rig.move_to_steps(18_000).await.unwrap(), 18_000);
    assert!(sim.inspect(|c| c.is_homed()), "re-homed before the move");
    assert_eq!(sim.inspect(|c| c.position_steps()), 18_000);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn another_board_behind_the_same_port_after_a_reconnect_is_refused() {
    let (sim, rig) = homed_slow_rig().await;
    sim.unplug_for(Duration::from_millis(300));
    sim.swap_board(*b"OTHERBRD");
    tokio::time::sleep(Duration::from_millis(100)).await;
    let error = rig.status().await.err().expect("refused");
    assert!(matches!(error, ControllerError::Changed { .. }), "{error}");
    assert!(error.to_string().contains("4F54484552425244"), "{error}");
}
