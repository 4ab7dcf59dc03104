"""The shipped robot files, installed as ``athena_hil.defaults``.

``robot.yaml`` is the default robot; ``profiles/`` holds alternative robot files and
``scenarios/`` the scripted inputs.  This folder is their editable source: the
package reads them through :mod:`importlib.resources`, so an installed copy finds
them without the repository.  Nothing here is code.
"""
