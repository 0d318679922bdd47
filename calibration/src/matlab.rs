//! MATLAB v5 MAT-files: reading and writing numeric arrays.
