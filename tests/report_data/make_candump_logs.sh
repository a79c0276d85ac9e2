#!/bin/sh
set -x
cd /tmp/cdump
ip link set vcan0 mtu 72 || true
candump -L vcan0 > real_L.log 2>err1.txt &
P1=$!
candump -ta vcan0 > real_ta.txt 2>err2.txt &
P2=$!
candump -ta -a -x vcan0 > real_ta_ax.txt 2>err3.txt &
P3=$!
sleep 1
cangen vcan0 -I 030 -L 8 -D i -g 1 -n 300
cangen vcan0 -e -I 1ABCDEF0 -L 5 -D r -g 1 -n 20
cangen vcan0 -R -I 123 -L 3 -g 1 -n 5
cangen vcan0 -I 701 -L 1 -D r -g 2 -n 10
cangen vcan0 -f -b -I 124 -L 12 -D r -g 1 -n 5
cangen vcan0 -I 555 -L 0 -g 1 -n 3
sleep 1
kill $P1 $P2 $P3
sleep 0.5
wc -l real_L.log real_ta.txt real_ta_ax.txt
