"""The VTK classes the library uses, each from its own ``vtkmodules`` module.

``import vtk`` loads every VTK module (0.6 s of each run's start-up, most of it rendering and IO
the library never touches); importing the few classes below takes 0.2 s. The other library
modules use this one as ``from . import vtk_imports as vtk``, so their code reads ``vtk.vtkPolyData``
as with the full package.
"""

from vtkmodules.vtkCommonCore import (VTK_DOUBLE, vtkDataArray, vtkDoubleArray, vtkIdTypeArray, vtkPoints,  # noqa: F401
                                      vtkStringArray, vtkVersion)
from vtkmodules.vtkCommonDataModel import (VTK_TETRA, vtkCellArray, vtkDataObject, vtkDataSetAttributes,  # noqa: F401
                                           vtkImageData, vtkPolyData, vtkStaticCellLocator, vtkUnstructuredGrid)
from vtkmodules.vtkFiltersCore import (vtkCleanPolyData, vtkFlyingEdges3D, vtkImplicitPolyDataDistance,  # noqa: F401
                                       vtkProbeFilter, vtkTriangleFilter, vtkWindowedSincPolyDataFilter)
from vtkmodules.vtkIOXML import (vtkXMLPolyDataReader, vtkXMLPolyDataWriter, vtkXMLReader,  # noqa: F401
                                 vtkXMLUnstructuredGridReader, vtkXMLUnstructuredGridWriter, vtkXMLWriter)
