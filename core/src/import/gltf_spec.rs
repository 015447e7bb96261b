//! The glTF 2.0 specification's constraints that the `gltf` crate's reader
//! relies on and its validation does not check.
//!
//! `gltf::Gltf::from_slice` validates indices and enums, but its reader
//! then assumes the rest of the specification: it panics on an image with
//! neither `uri` nor `bufferView` (`Image::source`), on an index or
//! texture-coordinate accessor of a component type the specification does
//! not allow (`unreachable!` in `Reader`), and, in builds with debug
//! assertions, on an accessor whose element size does not match what is
//! read (a `VEC2` `POSITION`), on `count: 0` and on offset arithmetic that
//! overflows; in release builds those last ones read the wrong bytes
//! silently. Its validation hook for `POSITION` indexes the accessor list
//! before the index itself is validated. The fuzzer (`fuzz/`, targets
//! `gltf` and `glb`) found each of these.
//!
//! [`parse`] therefore checks, before the reader sees the document: every
//! primitive's accessor indices (before validation), then the crate's
//! validation, then the specification's rules for the images and for
//! every accessor the importer reads (§3.6.2 "Accessors", §5.1 "accessor",
//! §3.7.2.1 "Meshes: attributes", §5.24.1 "mesh.primitive.indices"):
//! element types and component types per attribute semantic, `count ≥ 1`,
//! byte strides, and that each accessor's elements lie inside its buffer
//! view and each view inside its buffer. Each failure names the mesh,
//! primitive, attribute and accessor, so the file can be fixed.

use gltf::accessor::{DataType, Dimensions};
use gltf::mesh::Semantic;

use super::{ImportError, ImportLimits};

fn malformed(file: &str, message: impl Into<String>) -> ImportError {
    ImportError::Malformed {
        file: file.to_string(),
        message: message.into(),
    }
}

/// Parses `bytes` (glTF JSON or GLB) and checks it against the
/// specification as far as the importer reads it.
pub(super) fn parse(
    file_name: &str,
    bytes: &[u8],
    limits: &ImportLimits,
) -> Result<gltf::Gltf, ImportError> {
    // GLB §4.4.2: the header's `length` counts the whole file, its own 12
    // bytes included; the crate subtracts them from it unchecked.
    if let Some(length) = bytes.strip_prefix(b"glTF").and_then(|b| b.get(4..8))
        && u32::from_le_bytes(length.try_into().expect("4 bytes")) < 12
    {
        return Err(malformed(
            file_name,
            "the GLB header's length is less than the header's own 12 bytes",
        ));
    }
    let gltf::Gltf { document, blob } = gltf::Gltf::from_slice_without_validation(bytes)
        .map_err(|e| malformed(file_name, e.to_string()))?;
    let json = document.into_json();
    check_primitive_indices(file_name, &json)?;
    let document =
        gltf::Document::from_json(json).map_err(|e| malformed(file_name, e.to_string()))?;
    for buffer_view in document.views() {
        check_view(file_name, &buffer_view)?;
    }
    for (index, image) in document.as_json().images.iter().enumerate() {
        check_image(file_name, index, image)?;
    }
    for mesh in document.meshes() {
        for primitive in mesh.primitives() {
            check_primitive(file_name, &mesh, &primitive, limits)?;
        }
    }
    Ok(gltf::Gltf { document, blob })
}

/// The crate's validation hook reads `accessors[POSITION]` before the
/// index is checked, so an out-of-range index panics there.
fn check_primitive_indices(file_name: &str, json: &gltf::json::Root) -> Result<(), ImportError> {
    let accessors = json.accessors.len();
    for (m, mesh) in json.meshes.iter().enumerate() {
        for (p, primitive) in mesh.primitives.iter().enumerate() {
            let named = primitive.attributes.iter().map(|(semantic, index)| {
                (format!("attribute {}", semantic.to_string()), index.value())
            });
            let indices = primitive
                .indices
                .iter()
                .map(|index| ("indices".to_string(), index.value()));
            for (what, index) in named.chain(indices) {
                if index >= accessors {
                    return Err(malformed(
                        file_name,
                        format!(
                            "mesh {m} primitive {p}: {what} refers to accessor {index}, \
                             but the file has {accessors} accessors"
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

/// §5.18 "image": `uri` or `bufferView`, exactly one; `mimeType` is
/// required with `bufferView`.
fn check_image(
    file_name: &str,
    index: usize,
    image: &gltf::json::Image,
) -> Result<(), ImportError> {
    let problem = match (image.uri.is_some(), image.buffer_view.is_some()) {
        (false, false) => Some("has neither `uri` nor `bufferView`"),
        (true, true) => Some("has both `uri` and `bufferView`"),
        (false, true) if image.mime_type.is_none() => Some("has a `bufferView` but no `mimeType`"),
        _ => None,
    };
    match problem {
        Some(problem) => Err(malformed(
            file_name,
            format!(
                "image {index} {problem} (glTF 2.0 §5.18: exactly one source, and a `mimeType` with a `bufferView`)"
            ),
        )),
        None => Ok(()),
    }
}

/// §5.11 "bufferView": inside its buffer; a stride of 4 to 252 bytes.
fn check_view(file_name: &str, view: &gltf::buffer::View) -> Result<(), ImportError> {
    let end = view.offset().checked_add(view.length());
    if end.is_none_or(|end| end > view.buffer().length()) {
        return Err(malformed(
            file_name,
            format!(
                "buffer view {} (bytes {} + {}) ends past buffer {}'s {} bytes",
                view.index(),
                view.offset(),
                view.length(),
                view.buffer().index(),
                view.buffer().length()
            ),
        ));
    }
    if let Some(stride) = view.stride()
        && !(4..=252).contains(&stride)
    {
        return Err(malformed(
            file_name,
            format!(
                "buffer view {} has byteStride {stride}; glTF allows 4 to 252",
                view.index()
            ),
        ));
    }
    Ok(())
}

/// What the importer accepts for one attribute: element type and
/// (component type, whether it must be normalized) pairs, from §3.7.2.1.
struct Allowed {
    dimensions: Dimensions,
    components: &'static [(DataType, bool)],
}

const FLOAT_VEC3: Allowed = Allowed {
    dimensions: Dimensions::Vec3,
    components: &[(DataType::F32, false)],
};
const TEX_COORD: Allowed = Allowed {
    dimensions: Dimensions::Vec2,
    components: &[
        (DataType::F32, false),
        (DataType::U8, true),
        (DataType::U16, true),
    ],
};
const INDICES: Allowed = Allowed {
    dimensions: Dimensions::Scalar,
    components: &[
        (DataType::U8, false),
        (DataType::U16, false),
        (DataType::U32, false),
    ],
};

fn check_primitive(
    file_name: &str,
    mesh: &gltf::Mesh,
    primitive: &gltf::Primitive,
    limits: &ImportLimits,
) -> Result<(), ImportError> {
    let at = |what: &str| {
        format!(
            "mesh {} primitive {}: {what}",
            mesh.index(),
            primitive.index()
        )
    };
    for (semantic, accessor) in primitive.attributes() {
        let allowed = match semantic {
            Semantic::Positions | Semantic::Normals => FLOAT_VEC3,
            Semantic::TexCoords(_) => TEX_COORD,
            // Not read by the importer: colours, tangents, joints, weights
            // and application-specific attributes.
            _ => continue,
        };
        check_accessor(
            file_name,
            &at(&format!("attribute {}", semantic.to_string())),
            &accessor,
            &allowed,
            limits,
        )?;
    }
    if let Some(indices) = primitive.indices() {
        check_accessor(file_name, &at("indices"), &indices, &INDICES, limits)?;
    }
    Ok(())
}

/// §3.6.2: type and component type as the semantic allows, `count ≥ 1`,
/// elements inside the buffer view (`byteOffset + stride × (count − 1) +
/// element size ≤ byteLength`), and the same for a sparse accessor's
/// indices and values. `count` is also bounded by what the triangle limit
/// can use (three vertices a triangle), so an accessor without a buffer
/// view cannot make the reader produce 10^12 zeros.
fn check_accessor(
    file_name: &str,
    what: &str,
    accessor: &gltf::Accessor,
    allowed: &Allowed,
    limits: &ImportLimits,
) -> Result<(), ImportError> {
    let index = accessor.index();
    let fail =
        |message: String| malformed(file_name, format!("{what} (accessor {index}) {message}"));
    let (dimensions, data_type, normalized) = (
        accessor.dimensions(),
        accessor.data_type(),
        accessor.normalized(),
    );
    if dimensions != allowed.dimensions
        || !allowed
            .components
            .iter()
            .any(|&(t, n)| t == data_type && n == normalized)
    {
        let accepted: Vec<String> = allowed
            .components
            .iter()
            .map(|(t, n)| format!("{t:?}{}", if *n { " normalized" } else { "" }))
            .collect();
        return Err(fail(format!(
            "is {dimensions:?} of {data_type:?}{}; glTF requires {:?} of {}",
            if normalized { " normalized" } else { "" },
            allowed.dimensions,
            accepted.join(" or ")
        )));
    }
    let count = accessor.count() as u64;
    if count == 0 {
        return Err(fail("has count 0; glTF requires at least 1".into()));
    }
    let most = limits.max_triangles.saturating_mul(3);
    if count > most {
        return Err(fail(format!(
            "has {count} elements; a scene under max_triangles = {} uses at most {most}",
            limits.max_triangles
        )));
    }
    let element = (data_type.size() * dimensions.multiplicity()) as u64;
    if let Some(view) = accessor.view() {
        check_elements(
            &view,
            accessor.offset() as u64,
            count,
            element,
            "its elements",
        )
        .map_err(fail)?;
    }
    if let Some(sparse) = accessor.sparse() {
        let n = sparse.count() as u64;
        if n == 0 || n > count {
            return Err(fail(format!(
                "has {n} sparse elements; glTF requires 1 to its count ({count})"
            )));
        }
        let indices = sparse.indices();
        check_elements(
            &indices.view(),
            indices.offset() as u64,
            n,
            indices.index_type().size() as u64,
            "its sparse indices",
        )
        .map_err(fail)?;
        let values = sparse.values();
        check_elements(
            &values.view(),
            values.offset() as u64,
            n,
            element,
            "its sparse values",
        )
        .map_err(fail)?;
    }
    Ok(())
}

/// `count` elements of `element` bytes at `offset` in `view`, with the
/// view's stride (tightly packed without one), lie inside the view.
fn check_elements(
    view: &gltf::buffer::View,
    offset: u64,
    count: u64,
    element: u64,
    what: &str,
) -> Result<(), String> {
    let stride = view.stride().map_or(element, |s| s as u64);
    if stride < element {
        return Err(format!(
            "has {element}-byte elements in buffer view {}, whose byteStride is {stride}",
            view.index()
        ));
    }
    let end = stride
        .checked_mul(count - 1)
        .and_then(|n| n.checked_add(offset))
        .and_then(|n| n.checked_add(element));
    match end {
        Some(end) if end <= view.length() as u64 => Ok(()),
        _ => Err(format!(
            "needs {what} ({count} × {element} bytes, stride {stride}, from byte {offset}) \
             inside buffer view {}, which has {} bytes",
            view.index(),
            view.length()
        )),
    }
}
