"""Writes this folder's files with VTK itself (not a dependency of the project: run once, in a
scratch environment with `pip install vtk`, here VTK 9.7.2): one small sphere (8 x 6, 34 points,
64 triangles; its points and triangles in sphere.json) and a 2 x 2 plane of quads, in every layout
the readers of lpguide.geometry.vtk_legacy and lpguide.geometry.vtk_xml take. Run from this folder:
python make_files.py"""

import json

import vtk
from vtk.util.numpy_support import vtk_to_numpy

src = vtk.vtkSphereSource()
src.SetThetaResolution(8)
src.SetPhiResolution(6)
src.SetRadius(20.0)
src.SetCenter(1.0, 2.0, 3.0)
src.Update()
sphere = src.GetOutput()
plane = vtk.vtkPlaneSource()
plane.SetResolution(2, 2)
plane.Update()

for name, binary, version, header in [("sphere_ascii_51.vtk", False, 51, "vtk output"),
                                      ("sphere_binary_51.vtk", True, 51, "vtk output SPACE=RAS"),
                                      ("sphere_ascii_42.vtk", False, 42, "vtk output"),
                                      ("sphere_binary_42.vtk", True, 42, "vtk output")]:
    w = vtk.vtkPolyDataWriter()
    w.SetFileName(name)
    w.SetInputData(sphere)
    w.SetHeader(header)
    w.SetFileTypeToBinary() if binary else w.SetFileTypeToASCII()
    if version == 42:
        w.SetFileVersion(42)
    w.Write()
w = vtk.vtkPolyDataWriter()
w.SetFileName("plane_quads.vtk")
w.SetInputData(plane.GetOutput())
w.Write()

for name, mode, zlib, header64, big in [("sphere_ascii.vtp", "ascii", False, False, False),
                                        ("sphere_binary.vtp", "binary", False, False, False),
                                        ("sphere_binary_zlib.vtp", "binary", True, False, False),
                                        ("sphere_appended_raw.vtp", "appended", False, False, False),
                                        ("sphere_appended_raw_zlib_uint64.vtp", "appended", True, True, False),
                                        ("sphere_appended_base64.vtp", "appended64", False, False, True),
                                        ("sphere_appended_base64_zlib.vtp", "appended64", True, True, False)]:
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(name)
    w.SetInputData(sphere)
    if mode == "ascii":
        w.SetDataModeToAscii()
    elif mode == "binary":
        w.SetDataModeToBinary()
    else:
        w.SetDataModeToAppended()
        w.SetEncodeAppendedData(mode == "appended64")
    w.SetCompressorTypeToZLib() if zlib else w.SetCompressorTypeToNone()
    if header64:
        w.SetHeaderTypeToUInt64()
    if big:
        w.SetByteOrderToBigEndian()
    w.Write()
# as 3D Slicer saves a .vtp model: appended, zlib, the frame in a field-data string array SPACE
# (vtkMRMLModelStorageNode); and uncompressed, in ASCII
for name, compressed in [("slicer_ras_appended_zlib.vtp", True), ("slicer_ras_ascii.vtp", False)]:
    marked = vtk.vtkPolyData()
    marked.ShallowCopy(sphere)
    space = vtk.vtkStringArray()
    space.SetName("SPACE")
    space.InsertNextValue("RAS")
    fd = vtk.vtkFieldData()
    fd.AddArray(space)
    marked.SetFieldData(fd)
    w = vtk.vtkXMLPolyDataWriter()
    w.SetFileName(name)
    w.SetInputData(marked)
    w.SetCompressorTypeToZLib() if compressed else w.SetCompressorTypeToNone()
    w.SetDataModeToAppended() if compressed else w.SetDataModeToAscii()
    w.Write()
w = vtk.vtkXMLPolyDataWriter()
w.SetFileName("plane_quads.vtp")
w.SetInputData(plane.GetOutput())
w.Write()

with open("sphere.json", "w") as f:
    json.dump({"vtk": vtk.vtkVersion.GetVTKVersion(),
               "points": vtk_to_numpy(sphere.GetPoints().GetData()).tolist(),
               "triangles": vtk_to_numpy(sphere.GetPolys().GetConnectivityArray()).reshape(-1, 3).tolist()}, f)
