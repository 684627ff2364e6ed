from tdfh_rt.cli import entry

entry()
