//! ReferIt3D referring-expression files: Sr3D / Sr3D+ and Nr3D CSVs (`scan_id, target_id,
//! utterance, stimulus_id, …`), read by header name so both column orders work.
//!
//! `stimulus_id` is `<scan_id>-<instance_type>-<n>-<target_id>-<distractor ids…>` with n the
//! number of objects of the target's class in the scan (the target and n − 1 ≥ 1 distractors);
//! ReferIt3D calls an expression hard when n > 2 (two or more distractors). An utterance is
//! view-dependent when it uses one of ReferIt3D's view-dependent words (facing, looking,
//! front, behind, back, left, right, leftmost, rightmost, across).
//!
//! Invariants: CSV is RFC 4180 (quoted fields may hold commas, doubled quotes and newlines);
//! every record's `target_id` agrees with its `stimulus_id`; errors name the file, the line
//! of the record and the column.

use std::path::Path;

use crate::eval::EvalError;

/// One referring expression.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferItRecord {
    /// Line of the record's first field in the file (1-based; the header is line 1).
    pub line: usize,
    pub scan_id: String,
    pub target_id: u32,
    pub utterance: String,
    pub stimulus_id: String,
    pub instance_type: String,
    /// Objects of the target's class in the scan (n in the stimulus id).
    pub n_same_class: u32,
    /// From the stimulus id.
    pub distractor_ids: Vec<u32>,
    /// Sr3D's `anchor_ids` when present.
    pub anchor_ids: Vec<u32>,
    /// Sr3D's `reference_type` / `coarse_reference_type` when present.
    pub reference_type: Option<String>,
    pub coarse_reference_type: Option<String>,
    /// Nr3D's `correct_guess` when present.
    pub correct_guess: Option<bool>,
    pub hard: bool,
    pub view_dependent: bool,
}

/// Split CSV text into records of fields, with the line each record starts on.
pub fn parse_csv(text: &str, file: &str) -> Result<Vec<(usize, Vec<String>)>, EvalError> {
    let mut records = Vec::new();
    let mut field = String::new();
    let mut fields: Vec<String> = Vec::new();
    let mut line = 1usize;
    let mut start_line = 1usize;
    let mut in_quotes = false;
    let mut after_quote = false;
    let mut at_field_start = true;
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        if in_quotes {
            match c {
                '"' if chars.peek() == Some(&'"') => {
                    chars.next();
                    field.push('"');
                }
                '"' => {
                    in_quotes = false;
                    after_quote = true;
                }
                '\n' => {
                    line += 1;
                    field.push('\n');
                }
                _ => field.push(c),
            }
            continue;
        }
        match c {
            '"' if at_field_start => {
                in_quotes = true;
                at_field_start = false;
            }
            '"' => {
                return Err(EvalError::malformed(
                    file,
                    format!("line {line}"),
                    "a quote inside an unquoted field",
                ));
            }
            ',' => {
                fields.push(std::mem::take(&mut field));
                after_quote = false;
                at_field_start = true;
            }
            '\r' if chars.peek() == Some(&'\n') => {}
            '\n' => {
                fields.push(std::mem::take(&mut field));
                if !(fields.len() == 1 && fields[0].is_empty()) {
                    records.push((start_line, std::mem::take(&mut fields)));
                }
                fields.clear();
                line += 1;
                start_line = line;
                after_quote = false;
                at_field_start = true;
            }
            _ if after_quote => {
                return Err(EvalError::malformed(
                    file,
                    format!("line {line}"),
                    format!("text {c:?} after a closing quote"),
                ));
            }
            _ => {
                field.push(c);
                at_field_start = false;
            }
        }
    }
    if in_quotes {
        return Err(EvalError::malformed(
            file,
            format!("line {start_line}"),
            "a quoted field is never closed",
        ));
    }
    if !field.is_empty() || !fields.is_empty() {
        fields.push(field);
        records.push((start_line, fields));
    }
    Ok(records)
}

/// Parse a Python-style id list: `[1, 2, 3]`, `1 2 3` or empty.
fn parse_ids(s: &str, file: &str, at: &str) -> Result<Vec<u32>, EvalError> {
    s.trim()
        .trim_start_matches('[')
        .trim_end_matches(']')
        .split(|c: char| c == ',' || c.is_whitespace())
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<u32>()
                .map_err(|_| EvalError::malformed(file, at, format!("{t:?} is not an object id")))
        })
        .collect()
}

/// Split a stimulus id into (scan, instance type, n, target, distractors).
pub fn parse_stimulus(
    s: &str,
    file: &str,
    at: &str,
) -> Result<(String, String, u32, u32, Vec<u32>), EvalError> {
    let t: Vec<&str> = s.split('-').collect();
    let bad = |m: String| EvalError::malformed(file, at, format!("stimulus_id {s:?}: {m}"));
    if t.len() < 4 {
        return Err(bad(
            "expected <scan>-<class>-<n>-<target>-<distractors…>".into()
        ));
    }
    // The class may itself contain dashes; n sits where the remaining tokens are exactly n+1 ids.
    for k in 2..t.len() {
        let Ok(n) = t[k].parse::<u32>() else { continue };
        let rest = &t[k + 1..];
        if n >= 2 && rest.len() == n as usize && rest.iter().all(|x| x.parse::<u32>().is_ok()) {
            let ids: Vec<u32> = rest
                .iter()
                .map(|x| x.parse().expect("checked above"))
                .collect();
            return Ok((t[0].into(), t[1..k].join("-"), n, ids[0], ids[1..].to_vec()));
        }
    }
    Err(bad(
        "the object count does not match the ids that follow it".into(),
    ))
}

const VIEW_WORDS: &[&str] = &[
    "facing",
    "looking",
    "front",
    "behind",
    "back",
    "left",
    "right",
    "leftmost",
    "rightmost",
    "across",
];

/// True when the utterance uses a view-dependent word.
pub fn is_view_dependent(utterance: &str) -> bool {
    utterance
        .split(|c: char| !c.is_alphanumeric())
        .any(|w| VIEW_WORDS.contains(&w.to_ascii_lowercase().as_str()))
}

/// Parse a Sr3D or Nr3D CSV.
pub fn parse_referit_csv(text: &str, file: &str) -> Result<Vec<ReferItRecord>, EvalError> {
    let rows = parse_csv(text, file)?;
    let Some(((_, header), body)) = rows.split_first() else {
        return Err(EvalError::malformed(
            file,
            "line 1",
            "empty file: no header",
        ));
    };
    let col = |name: &str| header.iter().position(|h| h.trim() == name);
    let need = |name: &str| {
        col(name)
            .ok_or_else(|| EvalError::malformed(file, "line 1", format!("missing column {name:?}")))
    };
    let (c_scan, c_target, c_utt, c_stim) = (
        need("scan_id")?,
        need("target_id")?,
        need("utterance")?,
        need("stimulus_id")?,
    );
    let (c_anchor, c_ref, c_coarse, c_guess) = (
        col("anchor_ids"),
        col("reference_type"),
        col("coarse_reference_type"),
        col("correct_guess"),
    );
    let mut out = Vec::with_capacity(body.len());
    for (line, f) in body {
        if f.len() != header.len() {
            return Err(EvalError::malformed(
                file,
                format!("line {line}"),
                format!("{} fields, the header has {}", f.len(), header.len()),
            ));
        }
        let at = |c: &str| format!("line {line}, column {c}");
        let target_id: u32 = f[c_target].trim().parse().map_err(|_| {
            EvalError::malformed(
                file,
                at("target_id"),
                format!("{:?} is not an object id", f[c_target]),
            )
        })?;
        let (scan, class, n, stim_target, distractors) =
            parse_stimulus(f[c_stim].trim(), file, &at("stimulus_id"))?;
        if stim_target != target_id {
            return Err(EvalError::malformed(
                file,
                at("target_id"),
                format!("{target_id} differs from the stimulus id's target {stim_target}"),
            ));
        }
        if scan != f[c_scan].trim() {
            return Err(EvalError::malformed(
                file,
                at("scan_id"),
                format!(
                    "{:?} differs from the stimulus id's scan {scan:?}",
                    f[c_scan]
                ),
            ));
        }
        let anchor_ids = match c_anchor {
            Some(c) => parse_ids(&f[c], file, &at("anchor_ids"))?,
            None => Vec::new(),
        };
        let correct_guess = match c_guess {
            None => None,
            Some(c) => match f[c].trim().to_ascii_lowercase().as_str() {
                "true" | "1" => Some(true),
                "false" | "0" => Some(false),
                "" => None,
                other => {
                    return Err(EvalError::malformed(
                        file,
                        at("correct_guess"),
                        format!("{other:?} is not a boolean"),
                    ));
                }
            },
        };
        let opt = |c: Option<usize>| c.map(|c| f[c].trim().to_string()).filter(|s| !s.is_empty());
        out.push(ReferItRecord {
            line: *line,
            scan_id: scan,
            target_id,
            utterance: f[c_utt].clone(),
            stimulus_id: f[c_stim].trim().into(),
            instance_type: class,
            n_same_class: n,
            distractor_ids: distractors,
            anchor_ids,
            reference_type: opt(c_ref),
            coarse_reference_type: opt(c_coarse),
            correct_guess,
            hard: n > 2,
            view_dependent: is_view_dependent(&f[c_utt]),
        });
    }
    Ok(out)
}

/// Read a ReferIt3D CSV from disk.
pub fn load_referit_csv(path: &Path) -> Result<Vec<ReferItRecord>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
    parse_referit_csv(&text, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    const SR3D: &str = "scan_id,target_id,distractor_ids,utterance,stimulus_id,coarse_reference_type,reference_type,instance_type,anchors_types,anchor_ids\n\
scene0525_00,36,\"[39, 40, 41, 42]\",\"find the plant that is closest to the door\",scene0525_00-plant-5-36-39-40-41-42,horizontal,closest,plant,['door'],[12]\n\
scene0000_00,7,[8],\"the chair, \"\"left\"\" of the desk\",scene0000_00-office-chair-2-7-8,allocentric,left,office-chair,['desk'],\"[3]\"\n";

    #[test]
    fn parse_referit_csv_reads_sr3d_rows() {
        let r = parse_referit_csv(SR3D, "sr3d.csv").unwrap();
        assert_eq!(r.len(), 2);
        assert_eq!(r[0].target_id, 36);
        assert_eq!(r[0].distractor_ids, vec![39, 40, 41, 42]);
        assert_eq!(r[0].anchor_ids, vec![12]);
        assert!(r[0].hard && !r[0].view_dependent);
        assert_eq!(r[0].reference_type.as_deref(), Some("closest"));
        // Quoted comma, doubled quotes and a dashed class name.
        assert_eq!(r[1].utterance, "the chair, \"left\" of the desk");
        assert_eq!(r[1].instance_type, "office-chair");
        assert!(!r[1].hard && r[1].view_dependent);
        assert_eq!(r[1].line, 3);
    }

    #[test]
    fn parse_referit_csv_reads_nr3d_column_order() {
        let nr3d = "assignmentid,stimulus_id,utterance,correct_guess,speaker_id,listener_id,scan_id,instance_type,target_id\n\
a1,scene0001_00-lamp-3-4-5-6,\"The lamp on the\nnightstand\",True,s,l,scene0001_00,lamp,4\n\
a2,scene0001_00-lamp-3-5-4-6,the other lamp,False,s,l,scene0001_00,lamp,5\n";
        let r = parse_referit_csv(nr3d, "nr3d.csv").unwrap();
        assert_eq!(r.len(), 2);
        assert_eq!(r[0].utterance, "The lamp on the\nnightstand");
        assert_eq!(r[0].correct_guess, Some(true));
        assert_eq!(
            r[1].line, 4,
            "the quoted newline moves the next record down"
        );
        assert_eq!(r[1].distractor_ids, vec![4, 6]);
    }

    #[test]
    fn parse_referit_csv_rejects_malformed_input() {
        let h = "scan_id,target_id,utterance,stimulus_id\n";
        let cases = [
            (String::new(), "no header"),
            (
                "scan_id,utterance,stimulus_id\n".to_string(),
                "missing column \"target_id\"",
            ),
            (format!("{h}s0,1,hi\n"), "3 fields"),
            (format!("{h}s0,x,hi,s0-mug-2-1-2\n"), "column target_id"),
            (format!("{h}s0,1,hi,s0-mug-3-1-2\n"), "object count"),
            (format!("{h}s0,1,hi,s0-mug\n"), "stimulus_id"),
            (format!("{h}s0,9,hi,s0-mug-2-1-2\n"), "differs"),
            (format!("{h}s1,1,hi,s0-mug-2-1-2\n"), "column scan_id"),
            (
                format!("{h}s0,1,\"unterminated,s0-mug-2-1-2\n"),
                "never closed",
            ),
            (
                format!("{h}s0,1,\"a\"b,s0-mug-2-1-2\n"),
                "after a closing quote",
            ),
            (format!("{h}s0,1,a\"b,s0-mug-2-1-2\n"), "quote inside"),
        ];
        for (text, needle) in cases {
            let e = parse_referit_csv(&text, "bad.csv").unwrap_err().to_string();
            assert!(e.contains("bad.csv") && e.contains(needle), "{text:?}: {e}");
        }
        let e = parse_referit_csv(
            "scan_id,target_id,utterance,stimulus_id,anchor_ids\ns0,1,hi,s0-mug-2-1-2,[x]\n",
            "a.csv",
        );
        assert!(e.unwrap_err().to_string().contains("anchor_ids"));
    }

    #[test]
    fn parse_csv_handles_crlf_and_missing_final_newline() {
        let r = parse_csv("a,b\r\n1,\"2\"\r\n3,4", "x").unwrap();
        assert_eq!(
            r,
            vec![
                (1, vec!["a".into(), "b".into()]),
                (2, vec!["1".into(), "2".into()]),
                (3, vec!["3".into(), "4".into()])
            ]
        );
    }
}
