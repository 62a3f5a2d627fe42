//! Google encoded polylines at precision 6 (Valhalla's `shape`).

/// Decode into (lat, lon) pairs.
pub fn decode(s: &str) -> Result<Vec<(f64, f64)>, String> {
    let b = s.as_bytes();
    let (mut i, mut lat, mut lon) = (0usize, 0i64, 0i64);
    let mut out = Vec::new();
    let next = |i: &mut usize| -> Result<i64, String> {
        let (mut result, mut shift) = (0i64, 0u32);
        loop {
            let c = *b.get(*i).ok_or("truncated polyline")? as i64 - 63;
            if !(0..64).contains(&c) || shift > 60 {
                return Err(format!("bad polyline character at {}", *i));
            }
            *i += 1;
            result |= (c & 0x1f) << shift;
            shift += 5;
            if c < 0x20 {
                break;
            }
        }
        Ok(if result & 1 != 0 { !(result >> 1) } else { result >> 1 })
    };
    while i < b.len() {
        // Each delta is below 2^62 and the sums stay within ±180·10⁶ (checked
        // below), so the additions cannot overflow.
        lat += next(&mut i)?;
        lon += next(&mut i)?;
        if lat.abs() > 90_000_000 || lon.abs() > 180_000_000 {
            return Err(format!(
                "point {} out of range (lat {:.6}, lon {:.6}): not a polyline6 shape",
                out.len(),
                lat as f64 / 1e6,
                lon as f64 / 1e6
            ));
        }
        out.push((lat as f64 / 1e6, lon as f64 / 1e6));
    }
    Ok(out)
}

/// Encode (lat, lon) pairs.
pub fn encode(points: &[(f64, f64)]) -> String {
    let mut out = String::new();
    let (mut plat, mut plon) = (0i64, 0i64);
    let put = |v: i64, out: &mut String| {
        let mut v = if v < 0 { !(v << 1) } else { v << 1 };
        while v >= 0x20 {
            out.push((((v & 0x1f) | 0x20) as u8 + 63) as char);
            v >>= 5;
        }
        out.push((v as u8 + 63) as char);
    };
    for &(lat, lon) in points {
        let (la, lo) = ((lat * 1e6).round() as i64, (lon * 1e6).round() as i64);
        put(la - plat, &mut out);
        put(lo - plon, &mut out);
        plat = la;
        plon = lo;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let pts = vec![(60.165574, 24.9406), (60.165632, 24.940768), (-33.9, 151.2)];
        let d = decode(&encode(&pts)).unwrap();
        for (a, b) in pts.iter().zip(&d) {
            assert!((a.0 - b.0).abs() < 1e-6 && (a.1 - b.1).abs() < 1e-6);
        }
        assert!(decode("_").is_err());
    }

    #[test]
    fn huge_deltas_are_an_error_not_an_overflow() {
        // Four deltas of 2^61 would overflow the running sum; a coordinate
        // outside ±90/±180 is refused at the first point.
        let big = |v: i64| {
            let mut s = String::new();
            let mut v = v << 1;
            while v >= 0x20 {
                s.push((((v & 0x1f) | 0x20) as u8 + 63) as char);
                v >>= 5;
            }
            s.push((v as u8 + 63) as char);
            s
        };
        let text = [big(1 << 61), big(0), big(1 << 61), big(0), big(1 << 61), big(0), big(1 << 61), big(0)].concat();
        let e = decode(&text).unwrap_err();
        assert!(e.contains("out of range"), "{e}");
    }
}
