//! How nalgebra's vectors and matrices appear in the learner's JSON state: plain lists, a
//! matrix as a list of its rows (so `numpy.array(state["controller"]["K"])` has the shape
//! `(T, m, n)` of the Python API). Used through `#[serde(with = "...")]`.

use nalgebra::{DMatrix, DVector};
use serde::de::Error;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

fn rows_of(m: &DMatrix<f64>) -> Vec<Vec<f64>> {
    m.row_iter().map(|row| row.iter().copied().collect()).collect()
}

fn from_rows<E: Error>(rows: Vec<Vec<f64>>) -> Result<DMatrix<f64>, E> {
    let cols = rows.first().map_or(0, Vec::len);
    if rows.iter().any(|row| row.len() != cols) {
        return Err(E::custom("a matrix's rows differ in length"));
    }
    Ok(DMatrix::from_fn(rows.len(), cols, |i, j| rows[i][j]))
}

/// `DVector` as a list.
pub(crate) mod vector {
    use super::*;

    pub(crate) fn serialize<S: Serializer>(v: &DVector<f64>, s: S) -> Result<S::Ok, S::Error> {
        v.as_slice().serialize(s)
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<DVector<f64>, D::Error> {
        Ok(DVector::from_vec(Vec::deserialize(d)?))
    }
}

/// `DMatrix` as a list of rows.
pub(crate) mod matrix {
    use super::*;

    pub(crate) fn serialize<S: Serializer>(m: &DMatrix<f64>, s: S) -> Result<S::Ok, S::Error> {
        rows_of(m).serialize(s)
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<DMatrix<f64>, D::Error> {
        from_rows(Vec::deserialize(d)?)
    }
}

/// `Vec<DVector>` as a list of lists.
pub(crate) mod vectors {
    use super::*;

    pub(crate) fn serialize<S: Serializer>(v: &[DVector<f64>], s: S) -> Result<S::Ok, S::Error> {
        v.iter().map(|x| x.as_slice()).collect::<Vec<_>>().serialize(s)
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<DVector<f64>>, D::Error> {
        Ok(Vec::<Vec<f64>>::deserialize(d)?.into_iter().map(DVector::from_vec).collect())
    }
}

/// `Vec<DMatrix>` as a list of matrices, each a list of rows.
pub(crate) mod matrices {
    use super::*;

    pub(crate) fn serialize<S: Serializer>(v: &[DMatrix<f64>], s: S) -> Result<S::Ok, S::Error> {
        v.iter().map(rows_of).collect::<Vec<_>>().serialize(s)
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<DMatrix<f64>>, D::Error> {
        Vec::<Vec<Vec<f64>>>::deserialize(d)?.into_iter().map(from_rows).collect()
    }
}

/// Optional `(low, high)` bounds as `(m, 2)` rows `[low_i, high_i]`.
pub(crate) mod bounds {
    use super::*;

    type Bounds = Option<(Vec<f64>, Vec<f64>)>;

    pub(crate) fn serialize<S: Serializer>(bounds: &Bounds, s: S) -> Result<S::Ok, S::Error> {
        let rows: Option<Vec<[f64; 2]>> =
            bounds.as_ref().map(|(low, high)| low.iter().zip(high).map(|(l, h)| [*l, *h]).collect());
        rows.serialize(s)
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Bounds, D::Error> {
        let rows = Option::<Vec<[f64; 2]>>::deserialize(d)?;
        Ok(rows.map(|rows| rows.iter().map(|[l, h]| (*l, *h)).unzip()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize, Deserialize, PartialEq, Debug)]
    struct Holder {
        #[serde(with = "matrix")]
        m: DMatrix<f64>,
        #[serde(with = "matrices")]
        ms: Vec<DMatrix<f64>>,
        #[serde(with = "vector")]
        v: DVector<f64>,
    }

    #[test]
    fn matrices_are_rows_and_round_trip_exactly() {
        let m = DMatrix::from_row_slice(2, 3, &[1.0, 2.0, 3.0, 0.1, 1e-300, -7.25]);
        let holder =
            Holder { m: m.clone(), ms: vec![m.clone(), m.transpose()], v: DVector::from_vec(vec![0.3, 1.0 / 3.0]) };
        let json = serde_json::to_string(&holder).unwrap();
        assert!(json.starts_with(r#"{"m":[[1.0,2.0,3.0],[0.1,1e-300,-7.25]]"#), "{json}");
        assert_eq!(serde_json::from_str::<Holder>(&json).unwrap(), holder);
        assert!(serde_json::from_str::<Holder>(r#"{"m":[[1.0],[1.0,2.0]],"ms":[],"v":[]}"#).is_err());
    }
}
