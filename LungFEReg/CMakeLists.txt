#-----------------------------------------------------------------------------
set(MODULE_NAME LungFEReg)

#-----------------------------------------------------------------------------
# The library package LungFERegLib lives at the top of the repository (../LungFERegLib), beside
# this module folder, so that it is also a plain pip-installable Python package. Slicer imports it
# from the module's own folder (qt-scripted-modules/ is on sys.path), so it must be installed
# next to LungFEReg.py as qt-scripted-modules/LungFERegLib/*.py:
#  1. configure_file(... COPYONLY) copies each library file into
#     ${CMAKE_CURRENT_BINARY_DIR}/LungFERegLib/ at configure time (and again whenever it changes);
#  2. the copies are passed to SCRIPTS with absolute paths: ctkMacroCompilePythonScript installs an
#     absolute script path at its path relative to ${CMAKE_CURRENT_BINARY_DIR}, i.e. as
#     LungFERegLib/<file>.py beside LungFEReg.py, in the build tree and in the package.
# The sub-packages (fem/, fit/) are listed file by file as fem/<file>.py: configure_file creates the
# sub-folders, and they install as LungFERegLib/fem/<file>.py. Every file is listed explicitly (no
# wildcards): a new library module must be added here, and the pytest
# Testing/test_slicer_module.py fails until it is.
set(MODULE_LIBRARY_NAME LungFERegLib)
set(MODULE_LIBRARY_SOURCE_DIR ${CMAKE_CURRENT_SOURCE_DIR}/../${MODULE_LIBRARY_NAME})
set(MODULE_LIBRARY_FILES
  __init__.py
  _moved.py
  accuracy.py
  arguments.py
  batch.py
  cli.py
  cluster.py
  cohort_report.py
  compare.py
  distance.py
  fem/__init__.py
  fem/elasticity.py
  fem/kinematics.py
  fem/material.py
  fem/neo_hookean.py
  fem/ordering.py
  fem/pardiso.py
  fem/solvers.py
  field_of_view.py
  fit/__init__.py
  fit/coarse.py
  fit/displacement.py
  fit/hyperelastic.py
  fit/image.py
  fit/image_mismatch.py
  fit/pressure_field.py
  fit/problem.py
  fit/springs.py
  fit/steps.py
  fit/terms.py
  fitting.py
  frame_files.py
  frames.py
  geometry.py
  gmsh_meshing.py
  image_fit.py
  io.py
  landmarks.py
  masks.py
  mechanics.py
  mesh.py
  mesh_io.py
  meshing.py
  ordering.py
  outputs.py
  pardiso.py
  phantom.py
  phase_compare.py
  pipeline.py
  progress.py
  regions.py
  registration_fields.py
  report.py
  report_page.py
  resample.py
  runner.py
  slicer_adapter.py
  strain.py
  surfaces.py
  threads.py
  vtk_imports.py
  )

set(MODULE_LIBRARY_SCRIPTS)
foreach(file IN LISTS MODULE_LIBRARY_FILES)
  set(copied ${CMAKE_CURRENT_BINARY_DIR}/${MODULE_LIBRARY_NAME}/${file})
  configure_file(${MODULE_LIBRARY_SOURCE_DIR}/${file} ${copied} COPYONLY)
  list(APPEND MODULE_LIBRARY_SCRIPTS ${copied})
endforeach()

#-----------------------------------------------------------------------------
set(MODULE_PYTHON_SCRIPTS
  ${MODULE_NAME}.py
  ${MODULE_LIBRARY_SCRIPTS}
  )

set(MODULE_PYTHON_RESOURCES
  Resources/Icons/${MODULE_NAME}.png
  Resources/UI/${MODULE_NAME}.ui
  Resources/requirements.txt
  )

#-----------------------------------------------------------------------------
slicerMacroBuildScriptedModule(
  NAME ${MODULE_NAME}
  SCRIPTS ${MODULE_PYTHON_SCRIPTS}
  RESOURCES ${MODULE_PYTHON_RESOURCES}
  WITH_GENERIC_TESTS
  )

#-----------------------------------------------------------------------------
if(BUILD_TESTING)
  # Register the unittest subclass LungFERegTest in the main script as ctest "py_LungFEReg"
  # (runs Slicer --testing; any Python error fails the test).
  slicer_add_python_unittest(SCRIPT ${MODULE_NAME}.py)
endif()
