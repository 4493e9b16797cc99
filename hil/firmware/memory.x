/* QEMU's MPS2 AN386 (Cortex-M4) and AN500 (Cortex-M7) images: code in ZBT SSRAM1 at 0,
   data in SSRAM2/3 at 0x2000_0000. 4 MiB each; real STM32s have far less RAM: the firmware
   reports the heap and stack it used (see hil/firmware/README.md). */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
}
