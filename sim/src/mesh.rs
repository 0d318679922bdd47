//! Triangle meshes: loading (OBJ, PLY), normalisation, normals, PLY export.
