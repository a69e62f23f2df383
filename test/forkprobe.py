"""A stand-in node for test_forkserver.py: what a forked process looks like from the inside.

``python -m forkprobe report <code>``: print one JSON line (pid, parent, process group, session,
cwd, the environment variables named FORKPROBE_* and ROS_DOMAIN_ID, argv, signal dispositions and
mask) and exit with ``code``; ``sleep``: wait for a signal; ``raise``: an uncaught exception.
"""
import json
import os
import signal
import sys
import time


def main():
    what = sys.argv[1]
    if what == 'report':
        print(json.dumps({
            'pid': os.getpid(), 'ppid': os.getppid(), 'pgid': os.getpgid(0), 'sid': os.getsid(0),
            'cwd': os.getcwd(), 'argv': sys.argv, 'path0': sys.path[0],
            'env': {k: v for k, v in os.environ.items() if k.startswith('FORKPROBE_') or k == 'ROS_DOMAIN_ID'},
            'sigint_is_python_default': signal.getsignal(signal.SIGINT) is signal.default_int_handler,
            'sigterm': int(signal.getsignal(signal.SIGTERM)), 'sigchld': int(signal.getsignal(signal.SIGCHLD)),
            'sigpipe': int(signal.getsignal(signal.SIGPIPE)),
            'mask': sorted(int(s) for s in signal.pthread_sigmask(signal.SIG_BLOCK, [])),
            'cmdline': open('/proc/self/cmdline', 'rb').read().rstrip(b'\0').decode().split('\0'),
            'environ': [e for e in open('/proc/self/environ', 'rb').read().decode().split('\0') if e],
        }), flush=True)
        print('to stderr', file=sys.stderr, flush=True)
        return int(sys.argv[2])
    if what == 'sleep':
        print('sleeping', flush=True)
        while True:
            time.sleep(0.05)
    if what == 'raise':
        raise RuntimeError('forkprobe raised')
    return 2


if __name__ == '__main__':
    sys.exit(main())
