# Every oracle call in this process, one after another.
name: serial
