import sys

from qpa._qpa import main

sys.exit(main(["qpa", *sys.argv[1:]]))
