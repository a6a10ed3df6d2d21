//! Loader tests: every rejection reason with its line, mixed units, unsorted and interleaved
//! input.

use super::*;

fn load(text: &str) -> Loaded {
    read_csv(text.as_bytes(), |_| {}).expect("the header is right")
}

const HEADER: &str = "patient_id,time,kind,value,unit,carbs_g_per_l\n";

#[test]
fn every_rejection_reason_is_reported_with_its_line() {
    let body = [
        "p1,2019-03-02T14:05:00-07:00,bg,150,mg/dL,", // 2 ok
        "p1,2019-03-02 14:05,bg,150,mg/dL,",          // 3 bad time (no offset)
        "p1,yesterday,bg,150,mg/dL,",                 // 4 bad time
        "p1,2019-03-02T15:00:00Z,glucose,150,mg/dL,", // 5 unknown kind
        "p1,2019-03-02T15:00:00Z,bg,150,mg/dl,",      // 6 unit does not fit (never guessed)
        "p1,2019-03-02T15:00:00Z,insulin,2,mL/h,",    // 7 unit does not fit the kind
        "p1,2019-03-02T15:00:00Z,insulin,-1,U/h,",    // 8 negative
        "p1,2019-03-02T15:00:00Z,bg,NaN,mg/dL,",      // 9 not finite
        "p1,2019-03-02T15:00:00Z,bg,9,mg/dL,",        // 10 BG below 10 mg/dL
        "p1,2019-03-02T15:00:00Z,bg,90,mmol/L,",      // 11 BG above 1500 mg/dL after conversion
        "p1,2019-03-02T15:00:00Z,bg,abc,mg/dL,",      // 12 not a number
        ",2019-03-02T15:00:00Z,bg,150,mg/dL,",        // 13 missing patient
        "p1,2019-03-02T15:00:00Z,bg,150,mg/dL,140",   // 14 carbs on a BG row
        "p1,2019-03-02T15:00:00Z,feed,50,mL/h,-5",    // 15 negative carbs
        "p1,2019-03-02T15:00:00Z,insulin,150,U/h,",   // 16 insulin over 100 U/h
        "p1,2019-03-02T14:05:00-07:00,bg,151,mg/dL,", // 17 same instant as line 2
        "p1,2019-03-02T15:00:00Z,bg",                 // 18 short row
    ]
    .join("\n");
    let l = load(&format!("{HEADER}{body}\n"));
    assert_eq!(l.rows, 17);
    let lines: Vec<usize> = l.rejected.iter().map(|e| e.line).collect();
    assert_eq!(lines, (3..=18).collect::<Vec<_>>(), "{:#?}", l.rejected);
    let reason = |line: usize| l.rejected.iter().find(|e| e.line == line).unwrap().reason.clone();
    assert!(reason(3).contains("bad time") && reason(4).contains("bad time"));
    assert!(reason(5).contains("unknown kind"));
    assert!(reason(6).contains("does not fit") && reason(7).contains("does not fit"));
    assert!(reason(8).contains("negative"));
    assert!(reason(9).contains("not finite"));
    assert!(reason(10).contains("outside") && reason(11).contains("outside"));
    assert!(reason(12).contains("not a number"));
    assert!(reason(13).contains("patient_id"));
    assert!(reason(14).contains("feed rows only"));
    assert!(reason(15).contains("negative"));
    assert!(reason(16).contains("outside"));
    assert!(reason(17).contains("same time"));
    assert!(reason(18).contains("missing"));
    assert_eq!(l.patients.len(), 1);
    assert_eq!(l.patients[0].glucose.len(), 1);
}

#[test]
fn mixed_units_unsorted_rows_and_interleaved_patients_are_grouped_and_sorted() {
    let text = format!(
        "{HEADER}p2,2019-03-02T16:00:00Z,bg,10,mmol/L,\n\
         p1,2019-03-02T15:00:00Z,bg,180,mg/dL,\n\
         p2,2019-03-02T12:00:00Z,insulin,2,U/h,\n\
         p1,2019-03-02T12:00:00+01:00,bg,7.5,mmol/L,\n\
         p2,2019-03-02T10:00:00Z,feed,50,mL/h,169\n\
         p1,2019-03-02T13:00:00Z,insulin,1.5,U/h,\n\
         p2,2019-03-02T11:00:00Z,feed,60,mL/h,\n"
    );
    let l = load(&text);
    assert!(l.rejected.is_empty(), "{:?}", l.rejected);
    assert_eq!(l.patients.len(), 2);
    let p1 = &l.patients[0];
    assert_eq!(p1.patient_id, "p1");
    // 12:00+01:00 is 11:00Z: before 15:00Z.
    assert!((p1.glucose[0].1 - 7.5 * 18.016).abs() < 1e-9);
    assert!((p1.glucose[1].1 - 180.0).abs() < 1e-9);
    let p2 = &l.patients[1];
    assert!((p2.glucose[0].1 - 180.16).abs() < 1e-9);
    assert_eq!(p2.feed.len(), 2);
    assert_eq!(p2.feed[0].2, Some(169.0));
    assert!(p2.feed[0].0 < p2.feed[1].0);
}

#[test]
fn json_lines_give_the_same_records() {
    let csv =
        load(&format!("{HEADER}p1,2019-03-02T15:00:00Z,bg,180,mg/dL,\np1,2019-03-02T13:00:00Z,insulin,1.5,U/h,\n"));
    let jsonl = "{\"patient_id\":\"p1\",\"time\":\"2019-03-02T15:00:00Z\",\"kind\":\"bg\",\"value\":180,\"unit\":\"mg/dL\"}\n\
                 not json\n\
                 {\"patient_id\":\"p1\",\"time\":\"2019-03-02T13:00:00Z\",\"kind\":\"insulin\",\"value\":1.5,\"unit\":\"U/h\"}\n";
    let j = read_json_lines(jsonl.as_bytes(), |_| {});
    assert_eq!(j.patients, csv.patients);
    assert_eq!(j.rejected.len(), 1);
    assert_eq!(j.rejected[0].line, 2);
}
