use super::super::{parse_control_points, ControlPair};
use proptest::prelude::*;

/// Parses `text` as `pts.csv` and returns the error code and message.
fn check_err(text: &str, code: &str, message: &str) {
    let e = parse_control_points(text, "pts.csv").expect_err("must be refused");
    assert_eq!(e.code, code, "{}", e.message);
    assert_eq!(e.message, message);
}

const THREE: &str = "A,0,0,0,10,0,0\nB,1,0,0,11,0,0\nC,0,1,0,10,1,0\n";

#[test]
fn parses_header_comments_blank_lines_and_crlf() {
    let text = "\u{feff}# site survey 2026-12-01\r\n\
                Name, scan_x, scan_y, scan_z, design_x, design_y, design_z\r\n\
                \r\n\
                M1, 0.5, 1.0, -0.25, 1000.5, 2001.0, 99.75   # on the column\r\n\
                M2,1e-3,2,3,4,5,6\n\
                \t  \n\
                M3 , -1 , -2 , -3 , -4 , -5 , -6\n";
    let pairs = parse_control_points(text, "pts.csv").unwrap();
    assert_eq!(
        pairs,
        vec![
            ControlPair {
                name: "M1".into(),
                scan: [0.5, 1.0, -0.25],
                design: [1000.5, 2001.0, 99.75]
            },
            ControlPair {
                name: "M2".into(),
                scan: [0.001, 2.0, 3.0],
                design: [4.0, 5.0, 6.0]
            },
            ControlPair {
                name: "M3".into(),
                scan: [-1.0, -2.0, -3.0],
                design: [-4.0, -5.0, -6.0]
            },
        ]
    );
}

#[test]
fn header_only_counts_on_the_first_data_line() {
    // A marker literally called "name" after the first data line is a marker.
    let text = format!("{THREE}name,1,1,1,2,2,2\n");
    let pairs = parse_control_points(&text, "pts.csv").unwrap();
    assert_eq!(pairs.len(), 4);
    assert_eq!(pairs[3].name, "name");
}

#[test]
fn wrong_field_count_names_file_and_line() {
    check_err(
        "# c\nA,0,0,0,1,1\n",
        "wrong_field_count",
        "pts.csv:2: expected 7 comma-separated fields (name, scan_x, scan_y, scan_z, design_x, \
         design_y, design_z), found 6",
    );
    check_err(
        &format!("{THREE}D,1,2,3,4,5,6,7\n"),
        "wrong_field_count",
        "pts.csv:4: expected 7 comma-separated fields (name, scan_x, scan_y, scan_z, design_x, \
         design_y, design_z), found 8",
    );
}

#[test]
fn not_a_number_names_the_field() {
    check_err(
        "A,0,0,0,10,0,0\nB,1,0,0,11,0,0\nC,0,1,0,10,1m,0\n",
        "not_a_number",
        "pts.csv:3: design_y of marker C is not a number: \"1m\"",
    );
    check_err(
        "A,,0,0,10,0,0\n",
        "not_a_number",
        "pts.csv:1: scan_x of marker A is not a number: \"\"",
    );
}

#[test]
fn non_finite_is_refused() {
    check_err(
        "A,0,0,NaN,10,0,0\n",
        "non_finite",
        "pts.csv:1: scan_z of marker A is not finite: \"NaN\"",
    );
    check_err(
        "A,0,0,0,inf,0,0\n",
        "non_finite",
        "pts.csv:1: design_x of marker A is not finite: \"inf\"",
    );
    check_err(
        "A,0,0,0,1e999,0,0\n",
        "non_finite",
        "pts.csv:1: design_x of marker A is not finite: \"1e999\"",
    );
}

#[test]
fn duplicate_name_names_both_lines() {
    check_err(
        "A,0,0,0,10,0,0\n\nB,1,0,0,11,0,0\nA,0,1,0,10,1,0\n",
        "duplicate_name",
        "pts.csv:4: marker A is already defined on line 1",
    );
}

#[test]
fn empty_name_is_refused() {
    check_err(
        " ,0,0,0,10,0,0\n",
        "empty_name",
        "pts.csv:1: the marker name is empty",
    );
}

#[test]
fn fewer_than_three_pairs_is_refused_at_parse_time() {
    check_err(
        "name,a,b,c,d,e,f\nA,0,0,0,10,0,0\nB,1,0,0,11,0,0\n",
        "too_few_control_points",
        "pts.csv: 2 control point pairs given, at least 3 are needed",
    );
    check_err(
        "# nothing\n\n",
        "too_few_control_points",
        "pts.csv: 0 control point pairs given, at least 3 are needed",
    );
    check_err(
        "A,0,0,0,10,0,0\n",
        "too_few_control_points",
        "pts.csv: 1 control point pair given, at least 3 are needed",
    );
}

proptest! {
    #[test]
    fn written_pairs_parse_back_exactly(
        coords in proptest::collection::vec(proptest::array::uniform6(-1e6f64..1e6), 3..20),
        header in any::<bool>(),
    ) {
        let mut text = String::new();
        if header {
            text.push_str("name,scan_x,scan_y,scan_z,design_x,design_y,design_z\n");
        }
        for (i, c) in coords.iter().enumerate() {
            // `{}` prints the shortest string that parses back to the same f64.
            text.push_str(&format!("P{i}, {}, {}, {}, {}, {}, {} # c\n", c[0], c[1], c[2], c[3], c[4], c[5]));
        }
        let pairs = parse_control_points(&text, "p.csv").unwrap();
        prop_assert_eq!(pairs.len(), coords.len());
        for (p, c) in pairs.iter().zip(&coords) {
            prop_assert_eq!(p.scan, [c[0], c[1], c[2]]);
            prop_assert_eq!(p.design, [c[3], c[4], c[5]]);
        }
    }

    #[test]
    fn any_text_gives_pairs_or_a_positioned_error(text in "[A-Za-z0-9#,. \n-]{0,200}") {
        match parse_control_points(&text, "f.csv") {
            Ok(p) => prop_assert!(p.len() >= 3),
            Err(e) => prop_assert!(e.message.starts_with("f.csv:"), "{}", e.message),
        }
    }
}

#[test]
fn a_header_written_with_spaces_is_still_a_header() {
    let text = format!("NAME  scan_x scan_y scan_z design_x design_y design_z\n{THREE}");
    assert_eq!(parse_control_points(&text, "pts.csv").unwrap().len(), 3);
    // …but a name-like first field of a different word is data, and must then be well formed.
    check_err(
        &format!("names x y z\n{THREE}"),
        "wrong_field_count",
        "pts.csv:1: expected 7 comma-separated fields (name, scan_x, scan_y, scan_z, design_x, \
         design_y, design_z), found 1",
    );
}
