from endomd_batch.cli import main

main()
