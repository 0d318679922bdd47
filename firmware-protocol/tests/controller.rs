//! The controller state machine as the host sees it: answers, repeats, motion, lights, faults
//! and the LED safety timeout, all with injected time.

use firmware_protocol::*;

/// A controller on a test bench: frames in, decoded messages out, time under test control.
struct Bench {
    controller: Controller,
    now_us: u64,
    executed: Vec<(Seq, Request)>,
}

struct Log<'a>(&'a mut Vec<(Seq, Request)>);

impl ExecutionHook for Log<'_> {
    fn executed(&mut self, seq: Seq, request: &Request, _: &Response) {
        self.0.push((seq, *request));
    }
}

impl Bench {
    fn new(config: ControllerConfig) -> Self {
        Self {
            controller: Controller::new(config),
            now_us: 0,
            executed: Vec::new(),
        }
    }

    fn raw(&mut self, bytes: &[u8]) -> Vec<ControllerMessage> {
        self.controller
            .receive(bytes, self.now_us, &mut Log(&mut self.executed));
        self.drain()
    }

    fn drain(&mut self) -> Vec<ControllerMessage> {
        let mut out = vec![0u8; 4096];
        let n = self.controller.pop_output(&mut out);
        let mut decoder = FrameDecoder::new();
        out[..n]
            .iter()
            .filter_map(|&b| decoder.push(b).map(|p| decode_payload(p.unwrap()).unwrap()))
            .collect()
    }

    fn send(&mut self, seq: Seq, request: Request) -> Vec<ControllerMessage> {
        let mut frame = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(&HostMessage { seq, request }, &mut frame).unwrap();
        self.raw(&frame[..n])
    }

    fn reply(&mut self, seq: Seq, request: Request) -> Response {
        match self.send(seq, request).first() {
            Some(ControllerMessage::Reply { seq: s, response }) if *s == seq => *response,
            other => panic!("no reply to {request:?}: {other:?}"),
        }
    }

    /// Advances time in 1 ms loop iterations, collecting everything sent meanwhile.
    fn run_for_ms(&mut self, ms: u64) -> Vec<ControllerMessage> {
        let mut out = Vec::new();
        for _ in 0..ms {
            self.now_us += 1000;
            self.controller.tick(self.now_us);
            out.extend(self.drain());
        }
        out
    }

    fn hello(&mut self) -> Capabilities {
        match self.reply(
            1,
            Request::Hello {
                protocol_version: PROTOCOL_VERSION,
                session: 7,
            },
        ) {
            Response::Capabilities(caps) => caps,
            other => panic!("hello answered {other:?}"),
        }
    }
}

fn motion_done(messages: &[ControllerMessage]) -> Option<i32> {
    messages.iter().find_map(|m| match m {
        ControllerMessage::Event(Event::MotionDone { position }) => Some(*position),
        _ => None,
    })
}

#[test]
fn hello_reports_the_configured_capabilities() {
    let config = ControllerConfig {
        led_count: 72,
        steps_per_rev: 6400,
        ..Default::default()
    };
    let mut bench = Bench::new(config);
    let caps = bench.hello();
    assert_eq!(caps, config.capabilities());
    assert!(!caps.session_resumed, "the first Hello of a session");
    assert_eq!(caps.protocol_version, PROTOCOL_VERSION);
    assert_eq!(caps.max_frame as usize, MAX_FRAME_LEN);
}

#[test]
fn another_protocol_version_is_refused() {
    let mut bench = Bench::new(ControllerConfig::default());
    let answer = bench.reply(
        1,
        Request::Hello {
            protocol_version: 99,
            session: 1,
        },
    );
    assert_eq!(
        answer,
        Response::ProtocolMismatch {
            protocol_version: PROTOCOL_VERSION
        },
        "the answer names the controller's version, so the host can name both"
    );
}

#[test]
fn a_repeated_sequence_number_is_answered_again_but_executed_once() {
    let mut bench = Bench::new(ControllerConfig::default());
    bench.hello();
    let first = bench.send(5, Request::SetLight { led: 3, level: 100 });
    let again = bench.send(5, Request::SetLight { led: 3, level: 100 });
    assert_eq!(first, again);
    let executed: Vec<_> = bench.executed.iter().filter(|(seq, _)| *seq == 5).collect();
    assert_eq!(executed.len(), 1);
}

#[test]
fn a_new_session_is_not_answered_from_the_old_sessions_replies() {
    let mut bench = Bench::new(ControllerConfig::default());
    bench.hello();
    bench.reply(2, Request::SetLight { led: 0, level: 10 });
    bench.reply(
        3,
        Request::Hello {
            protocol_version: PROTOCOL_VERSION,
            session: 8,
        },
    );
    // seq 2 again, but from the new session: a different request that must run.
    assert_eq!(
        bench.reply(2, Request::SetLight { led: 1, level: 20 }),
        Response::Ack
    );
    assert_eq!(bench.controller.led_levels()[1], 20);
}

#[test]
fn motion_needs_homing_and_completes_only_when_the_motor_stops() {
    let config = ControllerConfig::default();
    let mut bench = Bench::new(ControllerConfig {
        index_offset_steps: 1000,
        ..config
    });
    bench.hello();
    assert_eq!(
        bench.reply(
            2,
            Request::MoveTo {
                position_steps: 100
            }
        ),
        Response::Error(ErrorCode::NotHomed)
    );
    let homing = bench.send(3, Request::Home);
    assert_eq!(
        homing[0],
        ControllerMessage::Reply {
            seq: 3,
            response: Response::Ack
        }
    );
    assert_eq!(
        motion_done(&homing),
        None,
        "homing must not complete instantly"
    );
    assert_eq!(motion_done(&bench.run_for_ms(2000)), Some(0));
    assert!(bench.controller.is_homed());

    let accepted = bench.send(
        4,
        Request::MoveTo {
            position_steps: 8000,
        },
    );
    assert_eq!(motion_done(&accepted), None);
    // 8000 steps at 4000 steps/s with 8000 steps/s² ramps: 2.5 s.
    let early = bench.run_for_ms(2400);
    assert_eq!(
        motion_done(&early),
        None,
        "MotionDone before the move finished"
    );
    match bench.reply(5, Request::QueryStatus) {
        Response::Status(status) => assert!(status.moving && status.position < 8000),
        other => panic!("{other:?}"),
    }
    assert_eq!(motion_done(&bench.run_for_ms(200)), Some(8000));
    assert_eq!(bench.controller.position_steps(), 8000);
}

#[test]
fn a_different_target_while_moving_is_busy_but_the_same_one_is_acknowledged() {
    let mut bench = Bench::new(ControllerConfig::default());
    bench.hello();
    bench.send(2, Request::Home);
    bench.run_for_ms(10);
    bench.send(
        3,
        Request::MoveTo {
            position_steps: 16000,
        },
    );
    bench.run_for_ms(100);
    assert_eq!(
        bench.reply(
            4,
            Request::MoveTo {
                position_steps: 16000
            }
        ),
        Response::Ack
    );
    assert_eq!(
        bench.reply(
            5,
            Request::MoveTo {
                position_steps: 100
            }
        ),
        Response::Error(ErrorCode::Busy)
    );
}

#[test]
fn out_of_range_values_are_refused() {
    let mut bench = Bench::new(ControllerConfig::default());
    bench.hello();
    assert_eq!(
        bench.reply(2, Request::SetLight { led: 96, level: 1 }),
        Response::Error(ErrorCode::OutOfRange)
    );
    assert_eq!(
        bench.reply(
            3,
            Request::SetLight {
                led: 0,
                level: 4096
            }
        ),
        Response::Error(ErrorCode::OutOfRange)
    );
    bench.send(4, Request::Home);
    bench.run_for_ms(10);
    assert_eq!(
        bench.reply(
            5,
            Request::MoveTo {
                position_steps: 10_000_000
            }
        ),
        Response::Error(ErrorCode::OutOfRange)
    );
}

#[test]
fn leds_go_off_after_the_safety_timeout_without_host_traffic() {
    let config = ControllerConfig {
        safety_timeout_ms: 500,
        ..Default::default()
    };
    let mut bench = Bench::new(config);
    bench.hello();
    bench.reply(
        2,
        Request::SetLight {
            led: 10,
            level: 2000,
        },
    );
    assert!(bench.run_for_ms(400).is_empty());
    bench.reply(3, Request::Ping); // traffic resets the watchdog
    assert!(bench.run_for_ms(400).is_empty());
    assert_eq!(bench.controller.led_levels()[10], 2000);
    let events = bench.run_for_ms(200);
    assert_eq!(bench.controller.led_levels()[10], 0);
    assert!(events.contains(&ControllerMessage::Event(Event::Fault {
        code: FaultCode::HostSilent
    })));
}

#[test]
fn strobe_lights_one_led_for_its_duration() {
    let mut bench = Bench::new(ControllerConfig::default());
    bench.hello();
    bench.reply(2, Request::SetLight { led: 1, level: 5 });
    assert_eq!(
        bench.reply(
            3,
            Request::Strobe {
                led: 4,
                level: 900,
                duration_us: 20_000
            }
        ),
        Response::Ack
    );
    assert!(bench.controller.trigger_active());
    assert_eq!(
        bench.controller.led_levels()[1],
        0,
        "a strobe lights its LED alone"
    );
    assert_eq!(bench.controller.led_levels()[4], 900);
    bench.run_for_ms(25);
    assert!(!bench.controller.trigger_active());
    assert_eq!(bench.controller.led_levels()[4], 0);
}

#[test]
fn emergency_stop_halts_darkens_and_latches_until_cleared() {
    let mut bench = Bench::new(ControllerConfig::default());
    bench.hello();
    bench.send(2, Request::Home);
    bench.run_for_ms(10);
    bench.send(
        3,
        Request::MoveTo {
            position_steps: 30000,
        },
    );
    bench.reply(4, Request::SetLight { led: 0, level: 100 });
    bench.run_for_ms(500);
    let stop = bench.send(5, Request::EmergencyStop);
    assert!(stop.contains(&ControllerMessage::Event(Event::Fault {
        code: FaultCode::EmergencyStop
    })));
    let stopped_at = bench.controller.position_steps();
    assert!(!bench.controller.is_moving());
    assert!(bench.controller.led_levels().iter().all(|&l| l == 0));
    bench.run_for_ms(100);
    assert_eq!(bench.controller.position_steps(), stopped_at);
    assert_eq!(
        bench.reply(6, Request::SetLight { led: 0, level: 1 }),
        Response::Error(ErrorCode::Fault)
    );
    assert_eq!(
        bench.reply(7, Request::Home),
        Response::Error(ErrorCode::Fault)
    );
    assert_eq!(bench.reply(8, Request::ClearFaults), Response::Ack);
    assert_eq!(
        bench.reply(9, Request::MoveTo { position_steps: 0 }),
        Response::Error(ErrorCode::NotHomed),
        "after an emergency stop the axis must be homed again"
    );
}

#[test]
fn a_stall_is_reported_and_latched() {
    let mut bench = Bench::new(ControllerConfig::default());
    bench.hello();
    bench.send(2, Request::Home);
    bench.run_for_ms(10);
    bench.send(
        3,
        Request::MoveTo {
            position_steps: 30000,
        },
    );
    bench.run_for_ms(300);
    bench.controller.inject_fault(FaultCode::Stall);
    let events = bench.drain();
    assert_eq!(
        events,
        vec![ControllerMessage::Event(Event::Fault {
            code: FaultCode::Stall
        })]
    );
    match bench.reply(4, Request::QueryStatus) {
        Response::Status(s) => {
            assert!(!s.moving && !s.homed && s.faults.contains(Faults::STALL));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn garbage_gets_a_frame_error_and_an_unknown_request_an_error_reply() {
    let mut bench = Bench::new(ControllerConfig::default());
    assert_eq!(
        bench.raw(&[0, 0x13, 0x37, 0x42, 0]),
        vec![ControllerMessage::FrameError(ErrorCode::BadFraming)]
    );
    assert_eq!(
        bench.raw(&[0, 5, 1, 2, 3, 4, 0]),
        vec![ControllerMessage::FrameError(ErrorCode::BadCrc)]
    );
    // A well-formed frame whose request variant (200) does not exist, with seq 42.
    let mut frame = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(&(42u16, 200u8), &mut frame).unwrap();
    assert_eq!(
        bench.raw(&frame[..n]),
        vec![ControllerMessage::Reply {
            seq: 42,
            response: Response::Error(ErrorCode::UnknownMessage)
        }]
    );
}

#[test]
fn stop_decelerates_and_reports_where_the_motor_stopped() {
    let mut bench = Bench::new(ControllerConfig::default());
    bench.hello();
    bench.send(2, Request::Home);
    bench.run_for_ms(10);
    bench.send(
        3,
        Request::MoveTo {
            position_steps: 60000,
        },
    );
    bench.run_for_ms(2000);
    assert_eq!(bench.reply(4, Request::Stop), Response::Ack);
    let done = motion_done(&bench.run_for_ms(1000)).expect("MotionDone after Stop");
    assert!(done > 0 && done < 60000);
    assert_eq!(done, bench.controller.position_steps());
}

#[test]
fn a_frame_whose_closing_delimiter_was_lost_is_ended_by_an_idle_line() {
    let mut bench = Bench::new(ControllerConfig::default());
    let mut frame = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(
        &HostMessage {
            seq: 3,
            request: Request::Ping,
        },
        &mut frame,
    )
    .unwrap();
    // Everything but the closing 0x00.
    assert!(bench.raw(&frame[..n - 1]).is_empty());
    bench.now_us += 2_000;
    assert!(bench.raw(&[]).is_empty(), "2 ms is within a frame's burst");
    bench.now_us += 10_000;
    assert_eq!(
        bench.raw(&[]),
        vec![ControllerMessage::Reply {
            seq: 3,
            response: Response::Pong
        }]
    );
}

#[test]
fn hello_says_whether_the_controller_kept_the_session_so_the_host_can_tell_a_restart() {
    let hello = |session| Request::Hello {
        protocol_version: PROTOCOL_VERSION,
        session,
    };
    let resumed = |response: Response| match response {
        Response::Capabilities(caps) => caps.session_resumed,
        other => panic!("hello answered {other:?}"),
    };
    let mut bench = Bench::new(ControllerConfig::default());
    assert!(!resumed(bench.reply(1, hello(77))));
    // A reconnect of the same host process: the controller kept running.
    assert!(resumed(bench.reply(2, hello(77))));
    // The controller restarted (a fresh state machine, as after a reset): the same host's
    // Hello is no longer recognised.
    let mut rebooted = Bench::new(ControllerConfig::default());
    assert!(!resumed(rebooted.reply(3, hello(77))));
}

#[test]
fn homing_on_a_model_axis_turns_forward_to_the_index_and_a_stop_leaves_it_unhomed() {
    let mut bench = Bench::new(ControllerConfig {
        index_offset_steps: 8000,
        ..Default::default()
    });
    bench.hello();
    bench.send(2, Request::Home);
    bench.run_for_ms(300);
    assert_eq!(bench.reply(3, Request::Stop), Response::Ack);
    bench.run_for_ms(1000);
    assert!(!bench.controller.is_homed(), "a homing run cut short");
    bench.send(4, Request::Home);
    assert_eq!(motion_done(&bench.run_for_ms(4000)), Some(0));
    assert!(bench.controller.is_homed());
}

#[test]
fn a_restarted_controller_refuses_commands_until_greeted_but_answers_queries() {
    let mut bench = Bench::new(ControllerConfig::default());
    assert_eq!(bench.reply(1, Request::Ping), Response::Pong);
    assert_eq!(
        bench.reply(2, Request::SetLight { led: 0, level: 1 }),
        Response::Error(ErrorCode::NotGreeted)
    );
    bench.hello();
    assert_eq!(
        bench.reply(3, Request::SetLight { led: 0, level: 1 }),
        Response::Ack
    );
}
