from ufm_coreg.cli.main import main

main()
