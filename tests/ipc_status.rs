//! Every status code end to end against a real `cleangate serve` on `synthetic:oft-tiny`: each bad
//! request gets its typed status naming the field, and the service keeps serving afterwards.

#[path = "ipc_common/mod.rs"]
mod common;

use cleangate_client::ClientError;
use cleangate_schema::{
    Field, HealthState, RequestHeader, RequestKind, Status, ViewShape, MAX_INSTRUCTION_BYTES, REQUEST_MAGIC,
};
use common::*;

fn infer_header() -> RequestHeader {
    let mut h = RequestHeader { kind: RequestKind::Infer as u32, ..RequestHeader::default() };
    h.set_views(&VIEWS);
    h.set_proprio(&[0.0; 8]);
    h.set_instruction("open the drawer");
    h
}

const PAYLOAD: usize = 2 * 224 * 224 * 3;

#[test]
fn every_bad_request_gets_its_status_and_names_the_field_and_serving_goes_on() {
    watchdog(600);
    let service = unique_service("status");
    let _server = ServerProc::start(&service, &[]);
    let mut c = connect(&service);
    wait_for(&mut c, HealthState::Ready);
    let payload = vec![7u8; PAYLOAD];
    let good = infer_header();

    let r = c.send_raw(&good, &payload).expect("ok request");
    assert_eq!(r.status(), Some(Status::Ok));
    assert_eq!((r.chunk_len, r.action_dim), (8, 7));
    assert!(r.actions().iter().all(|a| a.is_finite()));

    let mut cases: Vec<(&str, RequestHeader, usize, Status, Field)> = vec![
        ("magic", RequestHeader { magic: 0xdead_beef, ..good }, PAYLOAD, Status::BadMagic, Field::Magic),
        (
            "version",
            RequestHeader { schema_version: 999, ..good },
            PAYLOAD,
            Status::BadSchemaVersion,
            Field::SchemaVersion,
        ),
        ("kind", RequestHeader { kind: 77, ..good }, PAYLOAD, Status::BadRequestKind, Field::Kind),
        ("no views", RequestHeader { view_count: 0, ..good }, 0, Status::BadViewCount, Field::ViewCount),
        ("payload", good, PAYLOAD - 3, Status::BadPayloadLength, Field::Payload),
        ("proprio len", RequestHeader { proprio_len: 40, ..good }, PAYLOAD, Status::BadProprio, Field::ProprioLen),
        ("proprio dim", RequestHeader { proprio_len: 5, ..good }, PAYLOAD, Status::BadProprio, Field::ProprioLen),
        (
            "instruction len",
            RequestHeader { instruction_len: MAX_INSTRUCTION_BYTES as u32 + 1, ..good },
            PAYLOAD,
            Status::BadInstruction,
            Field::InstructionLen,
        ),
    ];
    // One view where the policy needs two: valid on the wire, refused by the engine.
    let mut one_view = good;
    one_view.set_views(&VIEWS[..1]);
    cases.push(("one view", one_view, PAYLOAD / 2, Status::BadViewCount, Field::ViewCount));
    let mut shape = good;
    shape.views[1] = ViewShape { channels: 4, ..ViewShape::rgb(224, 224) };
    cases.push(("channels", shape, PAYLOAD, Status::BadViewShape, Field::Views));
    let mut huge = good;
    huge.views[0] = ViewShape::rgb(5000, 10);
    cases.push(("huge view", huge, PAYLOAD, Status::BadViewShape, Field::Views));
    let mut nan = good;
    nan.proprio[2] = f32::NAN;
    cases.push(("nan proprio", nan, PAYLOAD, Status::BadProprio, Field::Proprio));
    let mut inf = good;
    inf.proprio[7] = f32::INFINITY;
    cases.push(("inf proprio", inf, PAYLOAD, Status::BadProprio, Field::Proprio));
    let mut utf8 = good;
    utf8.instruction[1] = 0xc3;
    utf8.instruction[2] = 0x28;
    cases.push(("bad utf-8", utf8, PAYLOAD, Status::BadInstruction, Field::Instruction));

    for (name, header, len, status, field) in cases {
        let r = c.send_raw(&header, &vec![1u8; len]).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(r.status(), Some(status), "{name}: {}", r.detail());
        assert_eq!(r.error_field, field as u32, "{name}: {}", r.detail());
        assert!(!r.detail().is_empty(), "{name}: empty detail");
        assert_eq!(r.magic, cleangate_schema::RESPONSE_MAGIC);
        // The service still serves after each bad request.
        assert_eq!(c.send_raw(&good, &payload).expect("good after bad").status(), Some(Status::Ok), "after {name}");
    }

    // The typed client API maps statuses to `Rejected`.
    let mut f = c.frame(&VIEWS).expect("frame");
    f.write_view(0, &payload[..PAYLOAD / 2]).expect("v0").write_view(1, &payload[..PAYLOAD / 2]).expect("v1");
    f.proprio(&[1.0; 3]).expect("proprio");
    match c.infer(f) {
        Err(ClientError::Rejected { status: Status::BadProprio, field: Field::ProprioLen, .. }) => {}
        other => panic!("expected Rejected(BadProprio), got {other:?}"),
    }
    assert_eq!(REQUEST_MAGIC, good.magic);
}

#[test]
fn overloaded_when_the_queue_is_full() {
    watchdog(600);
    let service = unique_service("overload");
    let _server = ServerProc::start(&service, &["--max-queue", "1"]);
    let mut c = connect(&service);
    wait_for(&mut c, HealthState::Ready);
    drop(c);
    // Six controllers at once: one is served, one waits in the queue, the rest are refused.
    for attempt in 0..5 {
        let barrier = std::sync::Arc::new(std::sync::Barrier::new(6));
        let handles: Vec<_> = (0..6)
            .map(|i| {
                let (service, barrier) = (service.clone(), barrier.clone());
                std::thread::spawn(move || {
                    let mut c = connect(&service);
                    let f = good_frame(&c, 1, true, i);
                    barrier.wait();
                    c.infer(f).err().and_then(|e| e.status())
                })
            })
            .collect();
        let statuses: Vec<_> = handles.into_iter().map(|h| h.join().expect("thread")).collect();
        assert!(statuses.iter().all(|s| s.is_none() || *s == Some(Status::Overloaded)), "{statuses:?}");
        if statuses.contains(&Some(Status::Overloaded)) {
            return;
        }
        eprintln!("attempt {attempt}: no overload this time ({statuses:?}), retrying");
    }
    panic!("never saw Overloaded with a queue of 1 and 6 simultaneous requests");
}

#[test]
fn load_failed_names_the_problem_and_health_says_failed() {
    watchdog(600);
    let service = unique_service("loadfail");
    let _server = ServerProc::start(&service, &["--model", "/nonexistent/cleangate-model"]);
    let mut c = connect(&service);
    let h = wait_for(&mut c, HealthState::Failed);
    assert!(h.detail.contains("nonexistent"), "{}", h.detail);
    let f = good_frame(&c, 1, true, 0);
    match c.infer(f) {
        Err(ClientError::Rejected { status: Status::LoadFailed, detail, .. }) => {
            assert!(detail.contains("nonexistent"), "{detail}")
        }
        other => panic!("expected LoadFailed, got {other:?}"),
    }
}
