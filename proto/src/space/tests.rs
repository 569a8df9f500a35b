use super::*;

#[test]
fn rejects_inverted_and_nan_bounds() {
    assert_eq!(BoxSpace::new(vec![0.0, 1.0], vec![1.0, 0.0]), Err(SpaceError::BadBound { index: 1, low: 1.0, high: 0.0 }));
    assert!(matches!(BoxSpace::new(vec![f64::NAN], vec![1.0]), Err(SpaceError::BadBound { index: 0, .. })));
    assert_eq!(BoxSpace::new(vec![0.0], vec![]), Err(SpaceError::LengthMismatch { low: 1, high: 0 }));
}

#[test]
fn deserialising_checks_bounds() {
    let bad: Result<BoxSpace, _> = serde_json::from_str(r#"{"low":[2.0],"high":[1.0]}"#);
    assert!(bad.is_err());
    let good: BoxSpace = serde_json::from_str(r#"{"low":[-1.0],"high":[1.0]}"#).unwrap();
    assert!(good.contains(&[0.5]));
    assert!(!good.contains(&[1.5]));
    assert!(!good.contains(&[0.0, 0.0]));
}
