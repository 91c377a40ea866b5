"""Data in and out: importers (ROS 2 bags, the authors' HDF5 datasets) and the Rerun export.

Each importer writes a recording with `RecordingWriter`; the exporter reads one with `Recording`.
Their optional dependencies (rosbags, h5py, rerun-sdk) are imported inside the functions that use
them, so `import ledpretext` stays light.
"""
