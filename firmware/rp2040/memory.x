/* Raspberry Pi Pico: 2 MiB QSPI flash (the first 256 bytes hold the second-stage boot loader), 264 KiB SRAM. */
MEMORY {
    BOOT2 : ORIGIN = 0x10000000, LENGTH = 0x100
    FLASH : ORIGIN = 0x10000100, LENGTH = 2048K - 0x100
    RAM   : ORIGIN = 0x20000000, LENGTH = 256K
}
