"""Project-wide plumbing, below every other package (lens_models, calib, scenes, harness, reports).

errors    HhcalError (every user mistake: one line, exit status 2), read_text
atomic    atomic_path / atomic_write_text / atomic_write_bytes: no half-written file is ever trusted
tomlw     the TOML writer of hhcal's own files
jsonfile  the JSON encoder (numpy, NaN -> null) and write_json
tables    the SPEC 5/6 tables: corners, poses (read, write, board -> camera)
rotations Rodrigues vectors, rotation matrices, the SO(3) right Jacobian, Kabsch
"""
