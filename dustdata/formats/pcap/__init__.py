"""Packet captures: classic libpcap and pcapng containers, IPv4 reassembly, UDP datagrams; read and write."""
