"""Writes the AFL dictionaries in this directory: python3 make_dicts.py (run here).
Each token is one the fuzzer would take long to guess byte by byte."""
def write(name, header, words):
    with open(name, 'w') as f:
        f.write(header)
        seen=set()
        for w in words:
            if w in seen: continue
            seen.add(w)
            out=''
            for ch in w:
                if ch in '\\"' or ord(ch) < 32 or ord(ch) > 126:
                    out += '\\x%02x' % ord(ch)
                else:
                    out += ch
            f.write('"%s"\n' % out)

usda = """#usda 1.0
def over class ( ) { } [ ] < > @ = , . : ; " '
references payload subLayers inherits specializes variantSets variants variantSet prepend append delete add reorder
instanceable kind active hidden defaultPrim upAxis metersPerUnit startTimeCode endTimeCode timeSamples customData doc
uniform custom rel connect None true false inf -inf nan
Xform Scope Mesh Sphere Cube Cylinder Cone Capsule Plane Camera Material Shader GeomSubset PointInstancer
DomeLight DistantLight SphereLight RectLight DiskLight CylinderLight
xformOp:translate xformOp:rotateXYZ xformOp:rotateX xformOp:rotateY xformOp:rotateZ xformOp:scale xformOp:transform xformOp:orient xformOpOrder !invert!
int float double half bool token string asset matrix4d point3f normal3f color3f float2 float3 double3 texCoord2f quatf quatd int[] float[] point3f[] normal3f[] token[] texCoord2f[]
faceVertexCounts faceVertexIndices points normals extent orientation leftHanded rightHanded subdivisionScheme none catmullClark doubleSided
primvars:st primvars:UVMap primvars:displayColor interpolation vertex faceVarying uniform constant varying indices elementSize
material:binding MaterialBindingAPI apiSchemas outputs:surface outputs:rgb outputs:r info:id UsdPreviewSurface UsdUVTexture UsdPrimvarReader_float2
inputs:diffuseColor inputs:emissiveColor inputs:metallic inputs:roughness inputs:opacity inputs:ior inputs:specularColor inputs:useSpecularWorkflow inputs:clearcoat inputs:file inputs:st inputs:varname inputs:wrapS inputs:wrapT inputs:scale inputs:bias inputs:sourceColorSpace sRGB raw
inputs:intensity inputs:exposure inputs:color inputs:radius inputs:width inputs:height inputs:angle inputs:texture:file inputs:texture:format latlong inputs:normalize inputs:enableColorTemperature inputs:colorTemperature shaping:cone:angle shaping:cone:softness
focalLength horizontalAperture verticalAperture clippingRange projection perspective orthographic radius size height axis visibility invisible inherited purpose render proxy guide
poleAxis scene protoIndices positions orientations scales prototypes
@t.png@ @a.usda@ @b.usdc@ </a> </a/b.c> PXR-USDC TOKENS STRINGS FIELDS FIELDSETS PATHS SPECS"""
write('usda.dict','# USDA keywords, prim types, schema attributes, punctuation; usdc section names.\n', usda.split())

gltf = """asset version generator minVersion copyright scene scenes nodes children mesh meshes camera cameras skin skins matrix rotation scale translation weights
primitives attributes POSITION NORMAL TANGENT TEXCOORD_0 TEXCOORD_1 COLOR_0 JOINTS_0 WEIGHTS_0 indices material mode targets
materials pbrMetallicRoughness baseColorFactor baseColorTexture metallicFactor roughnessFactor metallicRoughnessTexture normalTexture occlusionTexture emissiveTexture emissiveFactor alphaMode alphaCutoff doubleSided index texCoord strength
textures sampler samplers source images uri mimeType bufferView image/png image/jpeg magFilter minFilter wrapS wrapT
buffers byteLength bufferViews buffer byteOffset byteStride target accessors componentType count type normalized min max sparse values
SCALAR VEC2 VEC3 VEC4 MAT2 MAT3 MAT4 5120 5121 5122 5123 5125 5126 34962 34963
perspective orthographic yfov znear zfar aspectRatio xmag ymag
animations channels extensions extras extensionsUsed extensionsRequired name
KHR_lights_punctual lights light spot point directional intensity color range innerConeAngle outerConeAngle
KHR_materials_emissive_strength emissiveStrength KHR_materials_transmission transmissionFactor KHR_materials_ior ior KHR_texture_transform
data:application/octet-stream;base64, data:image/png;base64, data:application/gltf-buffer;base64,
glTF JSON BIN\x00 2.0 { } [ ] : , "" null true false -1 0 1 1e39 4294967295 18446744073709551615"""
write('gltf.dict','# glTF 2.0 JSON keys, enum values and GLB chunk tags.\n', [w.replace('\\x00','\x00') for w in gltf.split()])

obj = """v vt vn vp f l p g o s usemtl mtllib newmtl off 1 -1 / // # \\
Ka Kd Ks Ke Ns Ni Tf Tr d illum map_Ka map_Kd map_Ks map_Ke map_Ns map_d map_bump bump disp decal refl map_Pr Pr Pm Ps Pc Pcr aniso anisor norm
-o -s -t -bm -clamp -blendu -blendv -mm -texres -imfchan on
t.png m.mtl nan inf 1e38 -0 @@"""
write('obj.dict','# OBJ and MTL statements, texture options, number edge cases, the multi-file header.\n', obj.split())

json = """format camera position look_at up fov_y_degrees orthographic_height aperture_radius focus_distance clip materials shapes lights textures
type diffuse diffuse-texture conductor dielectric albedo eta k roughness ior texture scale emission material
quad sphere cube mesh corners center radius positions triangles normals uvs transform translate rotate axis degrees matrix
point spot distant environment environment-map intensity direction irradiance radiance inner_angle_degrees outer_angle_degrees
file path rgb8 rgb-f32 width height data
{ } [ ] : , "" null true false -1 0 1 1e39 32768"""
write('json.dict',"# Our scene format's keys and values (docs/scene-format.md).\n", json.split())

zipd = ["PK\x03\x04", "PK\x01\x02", "PK\x05\x06", "PK\x06\x06", "PK\x06\x07", "PK\x07\x08", "\xff\xff\xff\xff", "\x00\x00\x00\x00", "\x08\x00", "\x14\x00",
        ".usda", ".usdc", ".usd", ".obj", ".gltf", ".glb", ".json", ".mtl", ".png", "../", "/", "@@ "]
write('zip.dict', "# Zip record signatures, sizes and the extensions bundles care about.\n", zipd)
