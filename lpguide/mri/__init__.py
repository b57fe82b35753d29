"""The MRI side: DICOM series reading and writing, volumes, bone segmentation to STL/PCD, CT
label maps to per-level meshes. Imports lpguide's geometry, errors and io_utils only."""
