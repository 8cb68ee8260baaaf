"""The shipped configuration (YAML, the DBC, scenarios), installed as the data package
``rtcore.config_files``; this file only makes the folder importable so that an editable
install finds it too."""
