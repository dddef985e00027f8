//! "Only JSON objects are objects": serde's derived `Deserialize` for a struct also accepts a
//! sequence, filling the fields by position, so `"noise": [0.5, 0.1]` would read as
//! `{"sigma_v": 0.5, "sigma_theta": 0.1}`. Fields whose type is a struct go through these
//! helpers (`#[serde(deserialize_with = "...")]`), which ask the deserializer for a map only.
//!
//! A field-by-field attribute is easily forgotten (issue 28, finding 9: `noise`, `windows` and
//! `localization` were missed on some routes), so the structs clients send are made objects-only
//! themselves with [`objects_only!`](crate::objects_only): every field of their type, on every
//! route, refuses the sequence form.

use std::fmt;
use std::marker::PhantomData;

use serde::de::value::MapAccessDeserializer;
use serde::de::{Deserialize, Deserializer, MapAccess, SeqAccess, Visitor};

struct ObjectVisitor<T>(PhantomData<T>);

impl<'de, T: Deserialize<'de>> Visitor<'de> for ObjectVisitor<T> {
    type Value = T;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("a JSON object")
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<T, A::Error> {
        T::deserialize(MapAccessDeserializer::new(map))
    }
}

/// A struct that must be written as a JSON object.
pub fn object<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<T, D::Error> {
    d.deserialize_map(ObjectVisitor(PhantomData))
}

/// An optional struct: `null` or a JSON object.
pub fn object_opt<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<T>, D::Error> {
    struct Opt<T>(PhantomData<T>);
    impl<'de, T: Deserialize<'de>> Visitor<'de> for Opt<T> {
        type Value = Option<T>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("null or a JSON object")
        }
        fn visit_none<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
            object(d).map(Some)
        }
    }
    d.deserialize_option(Opt(PhantomData))
}

/// An optional array of structs, each a JSON object.
pub fn objects_opt<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<Vec<T>>, D::Error> {
    /// One element, read as an object.
    struct Element<T>(T);
    impl<'de, T: Deserialize<'de>> Deserialize<'de> for Element<T> {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            object(d).map(Element)
        }
    }
    struct Seq<T>(PhantomData<T>);
    impl<'de, T: Deserialize<'de>> Visitor<'de> for Seq<T> {
        type Value = Vec<T>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("an array of JSON objects")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
            let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(4096));
            while let Some(Element(x)) = seq.next_element::<Element<T>>()? {
                out.push(x);
            }
            Ok(out)
        }
    }
    struct Opt<T>(PhantomData<T>);
    impl<'de, T: Deserialize<'de>> Visitor<'de> for Opt<T> {
        type Value = Option<Vec<T>>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("null or an array of JSON objects")
        }
        fn visit_none<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_unit<E: serde::de::Error>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
            d.deserialize_seq(Seq(PhantomData)).map(Some)
        }
    }
    d.deserialize_option(Opt(PhantomData))
}

/// Make a struct deserialize from a JSON object only, whatever field or route it is read in.
/// The struct derives `Deserialize` with `#[serde(remote = "Self")]`, which turns the derived
/// code into an inherent `deserialize` (and, when it also derives `Serialize`, an inherent
/// `serialize`); this implements the traits around them: `objects_only!(Type)` for a type
/// that only deserializes, `objects_only!(Type, Serialize)` for one that derives both.
#[macro_export]
macro_rules! objects_only {
    ($ty:ty) => {
        impl<'de> serde::Deserialize<'de> for $ty {
            fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                struct ObjectOnly;
                impl<'de> serde::de::Visitor<'de> for ObjectOnly {
                    type Value = $ty;
                    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                        f.write_str("a JSON object")
                    }
                    fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<$ty, A::Error> {
                        // The inherent (derived) `deserialize`, fed the map.
                        <$ty>::deserialize(serde::de::value::MapAccessDeserializer::new(map))
                    }
                }
                d.deserialize_map(ObjectOnly)
            }
        }
    };
    ($ty:ty, Serialize) => {
        $crate::objects_only!($ty);
        impl serde::Serialize for $ty {
            fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                // The inherent (derived) `serialize`.
                <$ty>::serialize(self, s)
            }
        }
    };
}

#[cfg(test)]
mod tests {
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq, Default)]
    struct Inner {
        a: f64,
        #[serde(default)]
        b: f64,
    }

    #[derive(Debug, Deserialize)]
    struct Outer {
        #[serde(default, deserialize_with = "super::object")]
        inner: Inner,
        #[serde(default, deserialize_with = "super::object_opt")]
        maybe: Option<Inner>,
        #[serde(default, deserialize_with = "super::objects_opt")]
        rows: Option<Vec<Inner>>,
    }

    /// A struct made objects-only by [`objects_only!`]: refused as a sequence in a plain
    /// field (no helper), an optional one, a list, and when buffered (untagged enum).
    #[derive(Debug, serde::Serialize, Deserialize, PartialEq, Default)]
    #[serde(remote = "Self", deny_unknown_fields, default)]
    struct Spec {
        x: f64,
        y: f64,
    }
    crate::objects_only!(Spec, Serialize);

    #[derive(Debug, Deserialize)]
    struct Holder {
        #[serde(default)]
        spec: Spec,
        #[serde(default)]
        maybe: Option<Spec>,
        #[serde(default)]
        list: Vec<Spec>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(untagged)]
    #[allow(dead_code)]
    enum Either {
        Spec(Spec),
        Number(f64),
    }

    #[test]
    fn a_type_made_objects_only_refuses_sequences_wherever_it_is() {
        let ok: Holder = serde_json::from_str(r#"{"spec":{"x":1},"maybe":{"y":2},"list":[{}]}"#).unwrap();
        assert_eq!((ok.spec.x, ok.maybe.unwrap().y, ok.list.len()), (1.0, 2.0, 1));
        for bad in [r#"{"spec":[0.1,0.01]}"#, r#"{"maybe":[5]}"#, r#"{"list":[[1,2]]}"#, r#"{"spec":{"z":1}}"#] {
            let e = serde_json::from_str::<Holder>(bad).unwrap_err().to_string();
            assert!(!e.is_empty(), "{bad}");
        }
        let e = serde_json::from_str::<Holder>(r#"{"spec":[0.1,0.01]}"#).unwrap_err().to_string();
        assert!(e.contains("a JSON object"), "{e}");
        assert!(serde_json::from_str::<Either>("[1, 2]").is_err());
        assert!(matches!(serde_json::from_str::<Either>(r#"{"x":3}"#), Ok(Either::Spec(Spec { x: 3.0, y: 0.0 }))));
        // Serialize is still the derived one.
        assert_eq!(serde_json::to_string(&Spec { x: 1.0, y: 2.0 }).unwrap(), r#"{"x":1.0,"y":2.0}"#);
    }

    #[test]
    fn objects_only_at_every_level() {
        let ok: Outer = serde_json::from_str(r#"{"inner":{"a":1},"maybe":{"a":2,"b":3},"rows":[{"a":4}]}"#).unwrap();
        assert_eq!((ok.inner.a, ok.maybe.unwrap().b, ok.rows.unwrap()[0].a), (1.0, 3.0, 4.0));
        let none: Outer = serde_json::from_str(r#"{"maybe":null}"#).unwrap();
        assert!(none.maybe.is_none() && none.rows.is_none());
        for bad in [r#"{"inner":[1,2]}"#, r#"{"maybe":[1]}"#, r#"{"rows":[[1,2]]}"#, r#"{"inner":1}"#] {
            assert!(serde_json::from_str::<Outer>(bad).is_err(), "{bad}");
        }
    }
}
