from tdfh_rt.cli.main import entry

entry()
